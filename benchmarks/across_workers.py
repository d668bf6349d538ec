"""A benchmark's tasks across Ray workers: tasks per minute for 1, 2, ... worker slots.

``--workers ray`` in ``tf_zoo.py`` and ``families.py``: after the benchmark's usual
in-process run (the baseline, same tasks, same process), each of its tasks (one linear
task, one converter design) is submitted as one Ray task (``num_cpus=1``) to a Ray
instance with ``N`` worker slots, for each ``N`` of ``--ray-workers``; at most ``N``
tasks are in flight at a time. Without ``RAY_ADDRESS`` a local instance is started per
``N`` (``ray.init(num_cpus=N)``); with it, the tasks go to that cluster, ``N`` at a time.
Each Ray task exposes the driver's number of JAX host devices (results for a seed do not
depend on it, but the driver's count keeps every process alike) and returns the
benchmark's own row for its task; the rows, less their timing fields, must equal the
in-process rows, and the table says whether they do.

The rate counts from the first submission to the last result: it includes starting
each Ray worker process and its first compilations (loaded from the persistent
compilation cache once a structure has been compiled on the machine), not
``ray.init``, which is reported apart. A design run inside a Ray task starts its own
local sandboxed worker pool, as ``design()`` does by default: candidate code still runs
only behind that worker boundary. On a single small machine the slots share its cores
(every task's JAX already uses all of them), so more slots need not mean more tasks per
minute; the rate is what grows with the nodes of a real cluster. Ray sets
``OMP_NUM_THREADS`` to a task's ``num_cpus`` (1 here), which makes numpy's and scipy's
BLAS single-threaded in the Ray tasks (the table prints both settings): run the
benchmark with ``OMP_NUM_THREADS=1`` for an in-process rate with the same setting.

On an existing cluster every node needs the same Python and ``gencontrol_jax`` as for
``--workers ray`` designs, and, for ``families.py``, this checkout at the same path
(the cases are read from ``tests/test_families.py``); the benchmark's own functions are
sent by value.
"""

import json
import os
import socket
import sys
import time
import warnings

from gencontrol_jax.search.cluster import Workers, import_ray


def add_arguments(ap) -> None:
    ap.add_argument(
        "--workers",
        choices=[w.value for w in Workers],
        default=Workers.LOCAL.value,
        help="ray: also run every task as a Ray task and report tasks per minute",
    )
    ap.add_argument(
        "--ray-workers",
        type=int,
        nargs="+",
        default=[1, 2],
        metavar="N",
        help="with --workers ray: the numbers of Ray worker slots to measure (default 1 2)",
    )


def _on_worker(fn, devices: int, task):
    import gencontrol_jax as gc

    gc.use_host_devices(devices)
    where = (socket.gethostname(), os.getpid(), os.environ.get("OMP_NUM_THREADS", "unset"))
    return where, fn(task)


def comparable(row: dict, timing: tuple[str, ...]) -> str:
    """A row without its timing fields, as text (NaN and inf compare equal to themselves)."""
    return json.dumps(
        {k: v for k, v in row.items() if k not in timing}, sort_keys=True, default=float
    )


def _send_by_value(*functions) -> None:
    """The benchmark's modules are not installed on the Ray workers: pickle them by value."""
    ray = import_ray()
    for fn in functions:
        fn = getattr(fn, "func", fn)  # a functools.partial
        name = getattr(fn, "__module__", None)
        if name and name != "__main__" and not name.startswith("gencontrol_jax"):
            ray.cloudpickle.register_pickle_by_value(sys.modules[name])
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


def _init(ray, slots: int) -> tuple[bool, float]:
    """Connect (``RAY_ADDRESS``) or start a local instance with ``slots`` CPUs."""
    if ray.is_initialized():
        return False, 0.0
    address = os.environ.get("RAY_ADDRESS") or None
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        # Ray starts its processes with fork + exec: JAX's fork warning does not apply
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        ray.init(
            address=address,
            num_cpus=None if address else slots,
            include_dashboard=False,
            log_to_driver=False,
            configure_logging=False,
        )
    return True, time.perf_counter() - t0


def run_on_ray(fn, tasks: list, slots: int, devices: int, label=str) -> tuple[list, dict]:
    """``[fn(t) for t in tasks]``, each as a Ray task, at most ``slots`` in flight."""
    ray = import_ray()
    _send_by_value(fn)
    owns, start_s = _init(ray, slots)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_on_worker)
        fn_ref = ray.put(fn)
        out: list = [None] * len(tasks)
        index, pending, todo, done = {}, [], list(range(len(tasks))), 0
        processes, threads = set(), set()
        t0 = time.perf_counter()
        while todo or pending:
            while todo and len(pending) < slots:
                i = todo.pop(0)
                ref = remote.remote(fn_ref, devices, tasks[i])
                index[ref] = i
                pending.append(ref)
            ready, pending = ray.wait(pending, num_returns=1)
            for ref in ready:
                i = index.pop(ref)
                where, out[i] = ray.get(ref)
                processes.add(where[:2])
                threads.add(where[2])
                done += 1
                print(f"  [ray x{slots}] {done:3d}/{len(tasks)} {label(tasks[i])}", flush=True)
        wall = time.perf_counter() - t0
        nodes = sum(1 for k in ray.cluster_resources() if k.startswith("node:") and "__" not in k)
    finally:
        if owns:
            ray.shutdown()
    return out, {
        "wall_s": wall,
        "ray_init_s": start_s,
        "nodes": nodes,
        "processes": len(processes),
        "omp_num_threads": sorted(threads),
    }


def measure(
    fn,
    tasks: list,
    local_rows: list[dict],
    local_wall_s: float,
    *,
    slots: list[int],
    timing: tuple[str, ...],
    label=str,
) -> dict:
    """The in-process rate beside the Ray rates for each number of ``slots``, and whether
    every Ray row equals its in-process row (less ``timing``); prints the table."""
    import jax

    devices = len(jax.devices("cpu"))
    n = len(tasks)
    reference = [comparable(r, timing) for r in local_rows]
    runs = [
        {
            "executor": "local",
            "slots": None,
            "tasks": n,
            "wall_s": local_wall_s,
            "tasks_per_min": 60.0 * n / local_wall_s,
            "equal_to_local": True,
        }
    ]
    for k in slots:
        print(f"\nRay, {k} worker slot(s), {n} tasks:", flush=True)
        rows, info = run_on_ray(fn, tasks, k, devices, label)
        equal = [comparable(r, timing) == ref for r, ref in zip(rows, reference, strict=True)]
        runs.append(
            {
                "executor": "ray",
                "slots": k,
                "tasks": n,
                **info,
                "tasks_per_min": 60.0 * n / info["wall_s"],
                "equal_to_local": all(equal),
                "differ": [i for i, e in enumerate(equal) if not e],
            }
        )
    base = runs[0]["tasks_per_min"]
    print(
        f"\nTasks per minute ({n} tasks, {os.cpu_count()} CPU cores here, "
        f"{devices} JAX device(s) per process; Ray: num_cpus=1 per task, "
        f"{'RAY_ADDRESS' if os.environ.get('RAY_ADDRESS') else 'a local instance per row'}):"
    )
    print(
        f"{'executor':18s} {'slots':>5s} {'processes':>9s} {'wall s':>8s} {'tasks/min':>10s} "
        f"{'vs local':>9s} {'ray.init s':>10s}  results equal to local"
    )
    for r in runs:
        name = "local (in process)" if r["executor"] == "local" else "ray"
        init = f"{r['ray_init_s']:10.1f}" if "ray_init_s" in r else f"{'-':>10s}"
        same = "-" if r["executor"] == "local" else ("yes" if r["equal_to_local"] else "NO")
        if r.get("differ"):
            same += f" (tasks {r['differ']} differ)"
        print(
            f"{name:18s} {r['slots'] or '-':>5} {r.get('processes', 1):9d} {r['wall_s']:8.1f} "
            f"{r['tasks_per_min']:10.2f} {r['tasks_per_min'] / base:8.2f}x {init}  {same}"
        )
    ray_threads = sorted({t for r in runs[1:] for t in r["omp_num_threads"]})
    print(
        "(Every task's JAX already uses all of this machine's cores, so on one small machine "
        "more slots share the same cores and need not raise the rate; on a cluster each "
        "slot is a CPU of some node and the rate grows with the nodes. OMP_NUM_THREADS: "
        f"{os.environ.get('OMP_NUM_THREADS', 'unset')} in this process, "
        f"{', '.join(ray_threads)} in the Ray tasks (Ray sets it to a task's num_cpus), "
        "which sets numpy's and scipy's BLAS threads: set it alike here, e.g. "
        "OMP_NUM_THREADS=1, for a like-for-like in-process rate.)"
    )
    return {
        "devices_per_process": devices,
        "cpu_count": os.cpu_count(),
        "address": os.environ.get("RAY_ADDRESS") or "local",
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS", "unset"),
        "timing_fields_ignored": list(timing),
        "runs": runs,
        "all_equal": all(r["equal_to_local"] for r in runs),
    }
