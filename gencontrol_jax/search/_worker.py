"""The worker process (see :mod:`gencontrol_jax.search.worker`): run with
``python -m gencontrol_jax.search._worker PARENT_PID``.

Before it reads anything it arranges to die with its parent and lowers its own limits;
then it reads the setup (the run's problems) and answers tasks until told to exit.
Protocol output goes to a private copy of the original stdout; the process's own
stdout and stderr both go to the stderr file, so nothing a task prints can forge a
protocol line.
"""

import base64
import ctypes
import io
import json
import os
import pickle
import resource
import select
import signal
import struct
import sys
import time

PR_SET_PDEATHSIG = 1


def _die_with_parent(parent: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    # the parent may have died before prctl took effect (re-parented to init) -- except
    # inside a PID namespace, where the parent is bubblewrap's init (which has
    # --die-with-parent itself)
    if os.getppid() != parent and os.getpid() > 2:
        os._exit(0)


def set_group_niceness(pid, nice: int) -> bool:
    """Set the niceness of process ``pid``'s scheduling group (``/proc/PID/autogroup``;
    ``"self"``: this process's). The kernel allows an unprivileged change of any
    group's niceness every 100 ms, machine-wide (EAGAIN when another was changed just
    before): retried. ``False`` where there are no autogroups or the change is refused."""
    for _ in range(10):
        try:
            with open(f"/proc/{pid}/autogroup", "w") as f:
                f.write(str(nice))
            return True
        except BlockingIOError:
            time.sleep(0.11)
        except OSError:
            return False
    return False


def _limit_self() -> None:
    limits = json.loads(os.environ.get("GENCONTROL_WORKER_LIMITS", "{}"))
    cpu = int(limits.get("cpu_seconds", 3600))
    file_mb = int(limits.get("file_mb", 2048))
    nice = int(limits.get("nice", 0))
    if nice > 0:  # before any thread starts: they all inherit it
        # with the kernel's autogroups each session (a worker is one) is scheduled as a
        # group against the others, whatever its processes' niceness: the group's own
        # niceness is what lowers its share (set first: a parent that restores the
        # priority once this process's own niceness is lowered finds the group's too)
        set_group_niceness("self", nice)
        try:
            os.nice(nice)
        except OSError:
            pass
    for res, value in (
        (resource.RLIMIT_CPU, cpu),
        (resource.RLIMIT_FSIZE, file_mb << 20),
        (resource.RLIMIT_CORE, 0),
    ):
        try:
            _soft, hard = resource.getrlimit(res)
            new = value if hard == resource.RLIM_INFINITY else min(value, hard)
            resource.setrlimit(res, (new, new))
        except (ValueError, OSError):
            pass


def _read_exactly(fd: int, n: int) -> bytes:
    chunks = []
    while n > 0:
        chunk = os.read(fd, min(n, 1 << 20))
        if not chunk:  # the parent closed the pipe
            break
        chunks.append(chunk)
        n -= len(chunk)
    return b"".join(chunks)


def _read(fd: int):
    """The next message from the design process (unbuffered, so that :func:`_waiting`
    sees whether another is there)."""
    head = _read_exactly(fd, 8)
    if len(head) < 8:
        return None
    (n,) = struct.unpack("<Q", head)
    return pickle.loads(_read_exactly(fd, n))  # from the design process: trusted


def _waiting(fd: int) -> bool:
    """Is a task already there (a worker started for a candidate at once, not a spare)?"""
    return bool(select.select([fd], [], [], 0)[0])


def _default(o):
    import numpy as np

    if isinstance(o, np.ndarray | np.generic):
        return o.tolist()
    if hasattr(o, "value") and isinstance(o.value, str):  # enums
        return o.value
    return str(o)


class Channel:
    def __init__(self, fd: int):
        self.out = os.fdopen(fd, "w", buffering=1)

    def send(self, kind: str, payload) -> None:
        line = json.dumps({"kind": kind, kind: payload}, default=_default, allow_nan=True)
        self.out.write(line + "\n")
        self.out.flush()

    def emit(self, type_, **data) -> None:
        self.send("event", {"type": type_, **data})


def npy_b64(array) -> str:
    import numpy as np

    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return base64.b64encode(buf.getvalue()).decode()


#: the evosax packages whose ``__init__`` a worker skips (each imports all of its
#: algorithms), and the module of the one algorithm the library runs
_EVOSAX_PACKAGES = ("evosax.algorithms", "evosax.algorithms.population_based")
_EVOSAX_PSO = "evosax.algorithms.population_based.pso"


def import_pso() -> None:
    """Import evosax's PSO, the only algorithm the library runs
    (:func:`gencontrol_jax.tuning.pso._strategy`), without the rest of
    ``evosax.algorithms``, whose package imports every algorithm evosax has (learned
    strategies and their models among them: most of the package's import time, paid
    by every worker).

    The two packages above PSO's module are entered in ``sys.modules`` unexecuted (their
    files' folders, no ``__init__`` run), PSO's module is imported as usual (its own
    imports, relative ones included), and ``PSO`` is set on both packages, so that
    ``from evosax.algorithms import PSO`` gives evosax's class; no other name of them
    is there. Only for a worker: it runs the library's code and a candidate's, which
    cannot import evosax (its namespace has only the allowed names). Where any step
    fails (another evosax layout), every module under the packages that it entered or
    imported is dropped and the packages are imported as usual."""
    import importlib
    import importlib.util

    if _EVOSAX_PACKAGES[0] in sys.modules:
        return
    before = set(sys.modules)
    try:
        for name in _EVOSAX_PACKAGES:
            spec = importlib.util.find_spec(name)
            if spec is None or spec.submodule_search_locations is None:
                raise ImportError(f"{name} is not a package")
            module = importlib.util.module_from_spec(spec)
            sys.modules[name] = module
            parent, _, child = name.rpartition(".")
            setattr(sys.modules[parent], child, module)
        pso = importlib.import_module(_EVOSAX_PSO).PSO
        for name in _EVOSAX_PACKAGES:
            sys.modules[name].PSO = pso
    except Exception:
        # every module entered or imported under the packages goes (a submodule left
        # behind would be missing from its package's names when the package runs)
        for name in sorted(set(sys.modules) - before, reverse=True):
            if name == _EVOSAX_PACKAGES[0] or name.startswith(_EVOSAX_PACKAGES[0] + "."):
                del sys.modules[name]
        root = sys.modules.get("evosax")
        if root is not None and "algorithms" in vars(root):
            delattr(root, "algorithms")
        import evosax.algorithms  # noqa: F401


def main() -> None:
    parent = int(sys.argv[1]) if len(sys.argv) > 1 else os.getppid()
    _die_with_parent(parent)
    _limit_self()
    protocol_fd = os.dup(1)
    os.dup2(2, 1)  # stray prints go to the stderr file
    sys.stdout = sys.stderr
    channel = Channel(protocol_fd)
    stdin = os.dup(0)  # the protocol's input, private (as its output is)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    first = sys.argv[2:3] == ["first"]  # the run's first worker: its task comes at once
    cache = os.environ.get("GENCONTROL_COMPILATION_CACHE")
    import jax

    if cache:
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        from .. import _program_cache

        _program_cache.enable(os.path.join(cache, "programs"))
    from . import tasks  # before the setup: a worker started early imports while it waits

    import_pso()  # (before anything imports evosax.algorithms: the swarms' tuning does)
    setup = _read(stdin)
    if setup is None:
        return
    if not first and not _waiting(stdin):
        # a spare, waiting for its candidate: what attempts import later is imported now
        # (diffrax, for the finalist checks' reference solves), not in its candidate's
        # check. A worker whose task is already there (the run's first) imports it when
        # it needs it, if it does.
        import diffrax  # noqa: F401

    while True:
        task = _read(stdin)
        if task is None or task.get("task") == "exit":
            return
        try:
            result = tasks.run(task, setup, channel.emit)
        except (Exception, RecursionError) as e:  # a library error: report, never hang
            from .errors import describe_error

            result = {"ok": False, "stage": "worker", "reason": f"worker error{describe_error(e)}"}
        channel.send("result", result)


if __name__ == "__main__":
    main()
