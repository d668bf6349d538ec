"""Where candidate workers run: local processes (the default) or tasks on a Ray cluster.

Both executors hand the same tasks to the same sandboxed worker process
(:class:`~gencontrol_jax.search.worker.Worker`: scrubbed environment, wall-time /
memory / CPU limits, bubblewrap where the node has it). With Ray, the worker is
started *on a cluster node* by a Ray task, which only relays: it sends the task down
the worker's pipe and returns the worker's JSON reply and events. The isolation of a
candidate is therefore that of the node's worker, and each reply says which it was.

Faults: a Ray task whose process or node dies (a killed worker, a lost node) is
retried by Ray up to ``retries`` times (a task is a pure function of the run's
problems and the job: a retry gives the same numbers); after that, or when no answer
comes within the worker's wall-time limit (plus a margin) per try, its slot holds a
:class:`WorkerFailure` with the reason, and the design loop records a failed attempt
and goes on. A candidate that breaks its own worker (a hang, the memory limit, a
crash of the sandboxed process) is a failure of the candidate, not of the node: it
is reported as such and not retried.

Ray is an optional extra (``pip install -e ".[cluster]"``); the address comes from
``RAY_ADDRESS`` or ``[design] ray_address``, and without either a local Ray instance
is started with this machine's cores.
"""

import atexit
import enum
import hashlib
import os
import pickle
import socket
import time
import warnings

from .errors import sanitize
from .worker import Isolation, Limits, WorkerFailure, WorkerPool


class Workers(enum.StrEnum):
    """Which executor runs the candidate workers."""

    LOCAL = "local"
    RAY = "ray"


def import_ray():
    try:
        import ray
    except ImportError:
        raise ImportError(
            "workers = 'ray' needs Ray: pip install -e '.[cluster]' (or pip install 'ray>=2.40')"
        ) from None
    return ray


def init_ray(**options) -> None:
    """``ray.init(**options)`` (quiet: no dashboard, no worker logs on the driver's
    console). Ray starts its processes with fork + exec, so JAX's warning about forking
    a multithreaded process does not apply and is silenced for the call."""
    ray = import_ray()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **options)


# -- the node side: a Ray task relays to a warm local worker pool ----------------------
_NODE_POOLS: dict[str, WorkerPool] = {}
_STRENGTH = {Isolation.PROCESS: 0, Isolation.BUBBLEWRAP: 1}


def _close_node_pools() -> None:
    for pool in _NODE_POOLS.values():
        pool.close()
    _NODE_POOLS.clear()


atexit.register(_close_node_pools)


def _node_pool(key: str, setup: dict, limits: Limits, numeric: dict) -> WorkerPool:
    """This Ray worker process's pool for the run ``key`` (its problems, limits and
    numeric environment; kept warm between tasks: the next sandboxed worker is started
    while the current one works)."""
    pool = _NODE_POOLS.get(key)
    if pool is None:
        _close_node_pools()  # one run at a time per Ray worker process
        pool = _NODE_POOLS[key] = WorkerPool(setup, limits=limits, numeric=numeric)
    return pool


def _relay(key: str, setup: dict, task: dict, limits: Limits, numeric: dict, need: str) -> dict:
    """Runs on a cluster node: ``task`` in a sandboxed worker; its events and result
    (JSON data from the worker), or the reason the worker failed. A node whose sandbox
    is weaker than ``need`` (the design process's own) runs nothing."""
    t_start = time.time()
    events: list[dict] = []
    pool = _node_pool(key, setup, limits, numeric)
    node = {"host": socket.gethostname(), "pid": os.getpid(), "isolation": pool.level.value}
    if _STRENGTH[pool.level] < _STRENGTH[Isolation(need)]:
        return {
            "failure": f"node {node['host']} has {pool.level.value} isolation, weaker than the "
            f"design process's {need} (install bubblewrap there, or start the run with "
            "GENCONTROL_ISOLATION=process to accept plain processes)",
            "events": [],
            "node_refused": True,
            **node,
        }
    try:
        result = pool.run(task, events.append)
    except WorkerFailure as e:
        return {"failure": str(e), "events": events, **node}
    return {"result": result, "events": events, "t_start": t_start, "t_end": time.time(), **node}


def _probe() -> dict:
    from .worker import isolation

    level = isolation()
    return {"host": socket.gethostname(), "isolation": level.value, "text": level.text}


# -- the driver side -------------------------------------------------------------------
class RayPool:
    """Runs worker tasks as Ray tasks: same interface as :class:`WorkerPool` (``run``,
    ``map``, ``close``, ``level``, ``description``), but ``map`` runs its tasks in
    parallel on the cluster's workers.

    Every task carries the design process's numeric environment (``XLA_FLAGS``, host
    devices, platform: the same numbers on every node) and its isolation level, which
    no node may weaken: a node without bubblewrap refuses the task when the design
    process has it (``GENCONTROL_ISOLATION=process`` accepts plain processes)."""

    def __init__(
        self,
        setup: dict,
        *,
        limits: Limits = Limits(),
        address: str | None = None,
        retries: int = 2,
        num_cpus: float = 1.0,
        margin: float = 120.0,
    ):
        from .worker import isolation, numeric_environment

        if retries < 0 or num_cpus <= 0:
            raise ValueError("RayPool: retries >= 0 and num_cpus > 0")
        ray = import_ray()
        self.ray, self.limits, self.retries, self.margin = ray, limits, retries, margin
        self._owns = False
        if not ray.is_initialized():
            address = address or os.environ.get("RAY_ADDRESS") or None
            init_ray(address=address)
            self._owns = True
        self.address = address or "local"
        self.level = isolation()  # what this machine's own workers would have
        self._numeric = numeric_environment()
        blob = pickle.dumps((setup, limits, self._numeric), protocol=pickle.HIGHEST_PROTOCOL)
        self._key = hashlib.sha256(blob).hexdigest()[:16]
        try:
            self._setup = ray.put(setup)
            self._relay = ray.remote(
                num_cpus=num_cpus, memory=limits.memory_mb * 2**20, max_retries=retries
            )(_relay)
            # a node can run our code at all (same Python, gencontrol_jax installed)
            ray.get(ray.remote(num_cpus=0)(_probe).remote(), timeout=300)
        except Exception as e:  # a cluster that cannot run our code: one line, no leak
            self.close()
            first = sanitize((str(e).strip().splitlines() or [""])[0], 200)
            raise RuntimeError(
                f"the Ray cluster at {self.address} cannot run gencontrol_jax tasks "
                f"({type(e).__name__}: {first}); every node needs the same Python and "
                "gencontrol_jax installed"
            ) from None
        resources = ray.cluster_resources()
        self.nodes = sum(1 for k in resources if k.startswith("node:") and "__internal" not in k)
        self.slots = int(resources.get("CPU", 1) // num_cpus) or 1

    @property
    def description(self) -> dict:
        return {
            "executor": Workers.RAY.value,
            "address": self.address,
            "nodes": self.nodes,
            "parallel": self.slots,
            "retries": self.retries,
            "isolation": self.level.value,
            "text": f"Ray tasks ({self.nodes} node(s), {self.slots} at a time, a lost worker "
            f"retried {self.retries} time(s)), each starting a sandboxed worker on its node "
            f"that must be at least as isolated as this machine's: " + self.level.text,
        }

    def _submit(self, task: dict):
        return self._relay.remote(
            self._key, self._setup, task, self.limits, self._numeric, self.level.value
        )

    def _per_try(self) -> float:
        return (self.limits.wall_time + self.margin) * (self.retries + 1)

    def _collect(self, ref, deadline: float, t0: float, on_event) -> dict:
        ray = self.ray
        try:
            ready, _ = ray.wait([ref], timeout=max(0.0, deadline - time.monotonic()))
            if not ready:
                ray.cancel(ref, force=True)
                raise WorkerFailure(
                    f"no answer from the Ray cluster within {time.monotonic() - t0:.0f} s "
                    "(the task was cancelled)"
                )
            reply = ray.get(ref)
        except ray.exceptions.RayTaskError as e:  # an error in the relay itself: no retry
            first = sanitize((str(e).strip().splitlines() or [""])[-1], 200)
            raise WorkerFailure(f"the Ray task failed ({first})") from None
        except ray.exceptions.RayError as e:  # the process or node died, retries spent
            first = sanitize((str(e).strip().splitlines() or [""])[0], 200)
            raise WorkerFailure(
                f"Ray worker lost after {self.retries} retries ({type(e).__name__}: {first})"
            ) from None
        if on_event is not None:
            for event in reply.get("events", []):
                on_event(event)
            keys = ("host", "pid", "isolation", "t_start", "t_end")
            on_event({"type": "ran_on", **{k: reply[k] for k in keys if k in reply}})
        if "failure" in reply:
            raise WorkerFailure(reply["failure"])
        return reply["result"]

    def run(self, task: dict, on_event=None, *, last: bool = False) -> dict:
        """Run ``task`` on the cluster and wait for it (raises :class:`WorkerFailure`;
        ``last`` is the local pool's hint, of no use here: each task starts its own)."""
        t0 = time.monotonic()
        return self._collect(self._submit(task), t0 + self._per_try(), t0, on_event)

    def map(
        self,
        tasks: list[dict],
        on_event=None,
        on_done=None,
        *,
        last: bool = False,
        library: bool = False,
    ) -> list:
        """Run ``tasks`` in parallel (``last``: as :meth:`run`; ``library``: the local
        pool's hint, of no use here: each task runs in its own Ray task); slot ``i`` holds task
        ``i``'s result or its :class:`WorkerFailure`. As each task finishes (in any
        order), its events reach ``on_event(i, event)`` and its outcome ``on_done(i,
        outcome)``. The wait for the next result is bounded by one task's limits (each
        try: the worker's wall time plus a margin) from the last result or the start,
        times the queue's waves."""
        t0 = time.monotonic()
        waves = -(-len(tasks) // self.slots)  # tasks beyond the slots wait for a free one
        deadline = t0 + self._per_try() * waves
        refs = [self._submit(t) for t in tasks]
        index = {ref: i for i, ref in enumerate(refs)}
        out: list = [None] * len(tasks)
        waiting = list(refs)
        try:
            while waiting:
                ready, waiting = self.ray.wait(
                    waiting, num_returns=1, timeout=max(0.0, deadline - time.monotonic())
                )
                if not ready:  # the deadline passed: what is left is lost
                    ready, waiting = waiting, []
                for ref in ready:
                    i = index[ref]
                    forward = None if on_event is None else (lambda e, i=i: on_event(i, e))
                    try:
                        out[i] = self._collect(ref, deadline, t0, forward)
                    except WorkerFailure as e:
                        out[i] = e
                    if on_done is not None:
                        on_done(i, out[i])
                # a result came: the rest get a task's time from now
                deadline = max(deadline, time.monotonic() + self._per_try())
        finally:
            for ref in waiting:  # an early exit (interrupt, an error in a callback)
                self.ray.cancel(ref, force=True)
        return out

    def close(self) -> None:
        if self._owns and self.ray.is_initialized():
            self.ray.shutdown()
            self._owns = False


def executor(setup: dict, *, limits: Limits, workers: Workers | str = Workers.LOCAL, **ray_options):
    """The pool that runs a run's worker tasks: :class:`WorkerPool` (local processes) or
    :class:`RayPool` (``workers = "ray"``)."""
    workers = Workers(workers)
    if workers is Workers.RAY:
        return RayPool(setup, limits=limits, **ray_options)
    return WorkerPool(setup, limits=limits)
