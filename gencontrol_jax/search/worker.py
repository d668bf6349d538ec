"""The worker boundary: every candidate is loaded, traced, tuned and evaluated in a
separate process, and the design process only receives numbers.

A :class:`Worker` is one child process for one candidate (recycled per candidate, so
nothing a candidate does to its interpreter reaches the next). It is started with:

- a **scrubbed environment** (no API keys, no secrets: only what Python and JAX need);
- **limits**: a wall-time limit and a memory limit (resident set, watched by the
  parent), ``RLIMIT_CPU``, ``RLIMIT_FSIZE`` and no core dumps (set by the worker on
  itself before it reads any candidate code);
- **death with its parent**: ``PR_SET_PDEATHSIG`` (and bubblewrap's
  ``--die-with-parent``), so a SIGKILLed design process leaves nothing running;
- **OS isolation** where available (:func:`isolation`): with Debian's ``bubblewrap``,
  no network, a read-only file system except its scratch folder and the run's
  compilation cache, a private ``/tmp`` and PID namespace, and the unprivileged user
  ``nobody`` when started as root. Without bubblewrap the process boundary and the
  limits remain (``gencontrol doctor`` says which level runs).

The protocol: the parent writes length-prefixed pickles (trusted data: the run's own
problems and jobs) to the worker's stdin; the worker answers with JSON lines on its
stdout (events as they happen, then the result). The parent never unpickles anything
a worker sends. A :class:`WorkerPool` keeps the next worker started (Python and JAX
imported) while the current one works, so a candidate costs its trace and compile,
not an interpreter start. The run's first worker can start before its setup exists
(:func:`prestart`): the ``gencontrol`` command starts it as its first step, and
:func:`~gencontrol_jax.search.design` at its top, so the worker's interpreter and JAX
import overlap the design process's own imports and problem building.
"""

import atexit
import enum
import json
import os
import pickle
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import CancelledError, Future
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

from ._worker import set_group_niceness
from .errors import sanitize

MAX_REPLY = 256 << 20  # bytes of JSON a worker may send back


class Isolation(enum.StrEnum):
    """How a worker is isolated from the machine."""

    BUBBLEWRAP = "bubblewrap"
    PROCESS = "process"

    @property
    def text(self) -> str:
        if self is Isolation.BUBBLEWRAP:
            return (
                "no network, read-only file system except a scratch folder, "
                "private /tmp and PID namespace, user nobody; plus a separate process with "
                "a scrubbed environment, wall-time / memory / CPU limits, killed with its parent"
            )
        return (
            "separate process with a scrubbed environment, wall-time / memory / CPU limits, "
            "killed with its parent (no OS sandbox: bubblewrap not available)"
        )


def _bwrap_prefix(scratch: Path, writable: list[Path]) -> list[str]:
    args = [
        "bwrap",
        "--ro-bind", "/", "/",
        "--dev", "/dev",
        "--proc", "/proc",
        "--tmpfs", "/tmp",
        "--unshare-net",
        "--unshare-pid",
        "--unshare-ipc",
        "--unshare-uts",
        "--die-with-parent",
        "--new-session",
    ]  # fmt: skip
    if os.geteuid() == 0:
        args += ["--unshare-user", "--uid", "65534", "--gid", "65534"]
    # the private /tmp hides whatever lives under the real one: the interpreter, the
    # package and its import path stay visible (read-only) if they are there
    for path in _code_under_tmp():
        args += ["--ro-bind", str(path), str(path)]
    for path in (scratch, *writable):
        args += ["--bind", str(path), str(path)]
    return args


def _code_under_tmp() -> list[Path]:
    here = Path(__file__).resolve().parents[2]  # the folder holding gencontrol_jax/
    candidates = {Path(sys.prefix), Path(sys.base_prefix), here}
    candidates |= {Path(p) for p in sys.path if p}
    candidates |= {Path(p) for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p}
    out = []
    for p in candidates:
        try:
            p = p.resolve()
        except OSError:
            continue
        if p.exists() and (p == Path("/tmp") or Path("/tmp") in p.parents):
            out.append(p)
    # outermost first, and no path inside another one already bound
    out.sort(key=lambda p: len(p.parts))
    kept: list[Path] = []
    for p in out:
        if not any(k == p or k in p.parents for k in kept):
            kept.append(p)
    return kept


@lru_cache(maxsize=1)
def isolation(prefer: str = "auto") -> Isolation:
    """The strongest isolation that works on this machine (bubblewrap if a trial
    sandbox starts, else a plain process). ``GENCONTROL_ISOLATION=process`` forces the
    plain process; ``=bubblewrap`` makes its absence an error."""
    wanted = os.environ.get("GENCONTROL_ISOLATION", prefer)
    if wanted == Isolation.PROCESS:
        return Isolation.PROCESS
    ok = False
    if shutil.which("bwrap"):
        with tempfile.TemporaryDirectory() as tmp:
            try:
                ok = (
                    subprocess.run(
                        [*_bwrap_prefix(Path(tmp), []), "true"],
                        capture_output=True,
                        timeout=20,
                    ).returncode
                    == 0
                )
            except (OSError, subprocess.TimeoutExpired):
                ok = False
    if ok:
        return Isolation.BUBBLEWRAP
    if wanted == Isolation.BUBBLEWRAP:
        raise RuntimeError(
            "GENCONTROL_ISOLATION=bubblewrap, but bubblewrap is not installed or cannot "
            "start a sandbox here (apt-get install bubblewrap)"
        )
    return Isolation.PROCESS


# what a run's workers must see the same on every machine for the same numbers
NUMERIC_ENVIRONMENT = (
    "XLA_FLAGS",
    "JAX_NUM_CPU_DEVICES",
    "JAX_PLATFORMS",
    "GENCONTROL_HOST_DEVICES",
)


def scrubbed_environment(scratch: Path, numeric: dict | None = None) -> dict:
    """What a worker sees of the environment: nothing secret. ``numeric`` (names of
    :data:`NUMERIC_ENVIRONMENT` only) replaces this machine's values of those, so a
    worker on a cluster node computes as the design process's own workers would."""
    keep = {}
    names = (
        "PATH",
        "LANG",
        "LC_ALL",
        "PYTHONPATH",
        "VIRTUAL_ENV",
        "XLA_FLAGS",
        "JAX_NUM_CPU_DEVICES",
    )
    for name in (*names, "GENCONTROL_HOST_DEVICES", "GENCONTROL_ISOLATION"):
        if name in os.environ:
            keep[name] = os.environ[name]
    keep.update(
        HOME=str(scratch),
        TMPDIR=str(scratch),
        JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"),
        PYTHONDONTWRITEBYTECODE="1",
        PYTHONHASHSEED="0",
    )
    if numeric is not None:
        for name in NUMERIC_ENVIRONMENT:
            keep.pop(name, None)
            if name in numeric:
                keep[name] = str(numeric[name])
        keep.setdefault("JAX_PLATFORMS", "cpu")
    return keep


def numeric_environment() -> dict:
    """This process's values of :data:`NUMERIC_ENVIRONMENT` (for workers elsewhere)."""
    return {n: os.environ[n] for n in NUMERIC_ENVIRONMENT if n in os.environ}


@dataclass(frozen=True)
class Limits:
    wall_time: float = 600.0  # s per task
    memory_mb: int = 3000  # resident set
    cpu_seconds: int = 3600
    #: the worker's niceness (the comparison templates' worker: it takes mostly the CPU
    #: time the candidates leave)
    nice: int = 0


def compilation_cache_dir() -> Path | None:
    """Where workers keep JAX's persistent compilation cache: ``GENCONTROL_COMPILATION_CACHE``
    (``off`` disables it), else ``~/.cache/gencontrol_jax/xla``. Shared by every run on
    the machine, so a structure compiled once (same shapes) is loaded, not compiled, by
    the next worker, run or test that needs it."""
    value = os.environ.get("GENCONTROL_COMPILATION_CACHE")
    if value == "off":
        return None
    if value:
        return Path(value)
    return Path.home() / ".cache" / "gencontrol_jax" / "xla"


#: the worker tasks that run only the library's own code (a template named by the task,
#: never a candidate's source): the ones that may share a worker
LIBRARY_TASKS = frozenset({"baseline"})

#: what the ``report`` task sends first, in its ``report_waveforms`` event (the report
#: draws them while the task goes on); its result holds the rest
WAVEFORM_KEYS = ("waveforms", "envelope", "ideal_waveforms")


class WorkerFailure(RuntimeError):
    """The worker died, hung or exceeded a limit; the reason is one line."""


class TaskCancelled(Exception):
    """The caller's ``cancel`` event was set while a task ran: its worker was killed
    (not a failure of the task)."""


def _tree(pid: int) -> list[int]:
    """``pid`` and its descendants (bubblewrap's processes and the worker under them)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            todo += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except OSError:
            pass
    return out


def _rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and its descendants (MB): under bubblewrap the worker
    is a grandchild (bubblewrap, its PID namespace's init, then the worker)."""
    total = 0.0
    for p in _tree(pid):
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
        except OSError:
            pass
    return total


def _environment(scratch: Path, limits: Limits, cache_dir, numeric: dict | None) -> dict:
    """A worker's environment: scrubbed, with its limits and compilation cache."""
    env = scrubbed_environment(scratch, numeric)
    env["GENCONTROL_WORKER_LIMITS"] = json.dumps(
        {"cpu_seconds": limits.cpu_seconds, "file_mb": 2048, "nice": limits.nice}
    )
    if cache_dir is not None:
        env["GENCONTROL_COMPILATION_CACHE"] = str(cache_dir)
    return env


def _started_as(env: dict, scratch: Path, level) -> tuple:
    """What a worker process was started with (its environment and isolation), without
    the per-worker scratch folder."""
    return (level, tuple(sorted((k, v.replace(str(scratch), "")) for k, v in env.items())))


class Worker:
    """One worker process (one candidate). Start it early: it imports JAX and loads the
    run's problems before the first task arrives."""

    def __init__(
        self,
        setup: dict,
        *,
        limits: Limits = Limits(),
        level: Isolation | None = None,
        cache_dir: Path | str | None = "default",
        numeric: dict | None = None,
        first: bool = False,
    ):
        """``setup``: the run's problems, or ``None`` to give them later (:meth:`provide`;
        the process starts now and imports JAX meanwhile). ``first``: the run's first
        worker or one started for the task at hand, which follows its setup at once (it
        imports no spare's modules first)."""
        if cache_dir == "default":
            cache_dir = compilation_cache_dir()
        self.limits = limits
        self.level = level or isolation()
        self.scratch = Path(tempfile.mkdtemp(prefix="gencontrol-worker-"))
        os.chmod(self.scratch, 0o777)  # the sandbox user must write here
        writable = []
        if cache_dir is not None:
            cache_dir = Path(cache_dir)
            cache_dir.mkdir(parents=True, exist_ok=True)
            if self.level is Isolation.BUBBLEWRAP and os.geteuid() == 0:
                # the worker runs as nobody and must write its compiled programs; the
                # default cache is under /root, which other users cannot enter
                os.chmod(cache_dir, 0o777)
            writable.append(cache_dir)
        cmd = [sys.executable, "-m", "gencontrol_jax.search._worker", str(os.getpid())]
        cmd += ["first"] if first else []
        if self.level is Isolation.BUBBLEWRAP:
            cmd = [*_bwrap_prefix(self.scratch, writable), *cmd]
        env = _environment(self.scratch, limits, cache_dir, numeric)
        #: how this process was started, but for its scratch folder: a pool adopts a
        #: prestarted worker only if it would have started it the same way
        self.started_as = _started_as(env, self.scratch, self.level)
        self.thread = threading.get_ident()  # its parent-death signal fires when this ends
        self._stderr = open(self.scratch / "stderr.txt", "wb")
        self.proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            env=env,
            cwd=str(self.scratch),
            start_new_session=True,
        )
        self._buffer = b""
        # the setup (the run's problems: larger than a pipe's buffer) goes in from a
        # helper thread, so starting a worker never blocks on the child reading it; the
        # process itself is started from this thread, which must outlive it: Linux sends
        # the parent-death signal (ours and bubblewrap's) when the *thread* that started
        # a child exits, so a worker started from a short-lived thread was killed with it
        self._setup_error: WorkerFailure | None = None
        self._setup_value: Future = Future()
        if setup is not None:
            self._setup_value.set_result(setup)
        self._setup = threading.Thread(target=self._send_setup, daemon=True)
        self._setup.start()
        self.started = time.monotonic()

    def provide(self, setup: dict) -> None:
        """The setup of a worker started without one (sent from the helper thread)."""
        self._setup_value.set_result(setup)

    # -- protocol --------------------------------------------------------------------
    def _send_setup(self) -> None:
        try:
            self._write(self._setup_value.result())
        except CancelledError:  # closed before its setup came: nothing to send
            self._setup_error = WorkerFailure("the worker was closed before its setup")
        except WorkerFailure as e:
            self._setup_error = e
        except BaseException as e:  # a setup that does not pickle, a closed pipe
            self._setup_error = WorkerFailure(f"the worker's setup was not sent: {e!r}")

    def _send(self, obj, check=None) -> None:
        """Send ``obj`` once the setup is in (``check()``, which may raise, is called
        while the child still imports and reads its setup)."""
        if not self._setup_value.done():
            raise WorkerFailure("the worker has no setup yet (a prestarted worker not adopted)")
        while self._setup.is_alive():  # the child reads its setup once it has imported
            if check is not None:
                check()
            self._setup.join(0.05)
        if self._setup_error is not None:
            raise self._setup_error
        self._write(obj)

    def _write(self, obj) -> None:
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        try:
            self.proc.stdin.write(struct.pack("<Q", len(data)) + data)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            raise WorkerFailure(self._died("the worker exited before its task")) from None

    def _died(self, what: str) -> str:
        code = self.proc.poll()
        tail = ""
        try:
            text = (self.scratch / "stderr.txt").read_text(errors="replace").strip().splitlines()
            tail = text[-1] if text else ""
        except OSError:
            pass
        status = f"exit {code}" if code is not None else "running"
        if code is not None and code < 0:
            status = f"killed by signal {signal.Signals(-code).name}"
        return f"{what} ({status})" + (f": {sanitize(tail)}" if tail else "")

    def request(
        self,
        task: dict,
        on_event=None,
        cancel: threading.Event | None = None,
        clock: threading.Event | None = None,
    ) -> dict:
        """Send ``task``; forward events to ``on_event``; return the result (JSON data).

        Raises :class:`WorkerFailure` when the worker dies, hangs past the wall-time
        limit (its import and setup included) or exceeds the memory limit, and
        :class:`TaskCancelled` once ``cancel`` is set (the worker is killed then, at
        once, also while it still imports). With ``clock`` (the comparison templates'
        worker while the design rounds run), the wall-time limit counts from when it is
        set, and a worker started at a lower priority (``Limits.nice``) gets its
        scheduling group's back then (:meth:`restore_priority`).
        """
        wall = self.limits.wall_time
        deadline = time.monotonic() + wall
        restoring = clock is not None  # the priority to give back once the clock is set

        def check() -> None:
            nonlocal deadline, restoring
            if cancel is not None and cancel.is_set():
                self.kill()
                raise TaskCancelled("the task was cancelled")
            if clock is not None and not clock.is_set():
                deadline = time.monotonic() + wall
            elif restoring:
                # (a worker lowers itself as it starts: until then there is nothing to
                # restore, and long after, nothing was lowered)
                restoring = not self.restore_priority() and time.monotonic() - self.started <= 30
            if time.monotonic() > deadline:
                self.kill()
                raise WorkerFailure(
                    f"timed out after {wall:.0f} s (hang at import, trace or run time)"
                )

        self._send(task, check)
        fd = self.proc.stdout.fileno()
        while True:
            check()
            while b"\n" in self._buffer:
                line, self._buffer = self._buffer.split(b"\n", 1)
                msg = self._parse(line)
                if msg.get("kind") == "event":
                    if on_event is not None:
                        on_event(msg.get("event", {}))
                elif msg.get("kind") == "result":
                    return msg.get("result", {})
            if _rss_mb(self.proc.pid) > self.limits.memory_mb:
                self.kill()
                raise WorkerFailure(f"exceeded the memory limit of {self.limits.memory_mb} MB")
            ready, _, _ = select.select([fd], [], [], 0.05)
            if ready:
                chunk = os.read(fd, 1 << 20)
                if not chunk:
                    self.proc.wait()
                    raise WorkerFailure(self._died("the worker process crashed"))
                self._buffer += chunk
                if len(self._buffer) > MAX_REPLY:
                    self.kill()
                    raise WorkerFailure("the worker sent more than the reply limit")

    @staticmethod
    def _parse(line: bytes) -> dict:
        try:
            msg = json.loads(line)
        except (ValueError, UnicodeDecodeError):
            return {}
        return msg if isinstance(msg, dict) else {}

    def restore_priority(self) -> bool:
        """Give a worker started at a lower priority (``Limits.nice``) the normal one
        back: its scheduling group's niceness set to 0 (with the kernel's autogroups
        that is what counts between processes, and an unprivileged process may raise
        a group back to 0), and, where this process may (``CAP_SYS_NICE``, as root
        usually has), its threads' own. Returns whether the worker had lowered itself
        (``False`` until it has: its threads' niceness is the last thing it sets, after
        its group's); a worker restored once needs nothing more."""
        if self.limits.nice <= 0:
            return True
        pids = _tree(self.proc.pid)
        tasks = []
        for pid in pids:
            try:
                tasks += [int(t.name) for t in Path(f"/proc/{pid}/task").iterdir()]
            except OSError:  # gone
                pass
        lowered = []
        for tid in tasks:
            try:
                if os.getpriority(os.PRIO_PROCESS, tid) > 0:
                    lowered.append(tid)
            except OSError:
                pass
        if not lowered:
            return False
        groups = set()
        for pid in pids:
            try:
                group = Path(f"/proc/{pid}/autogroup").read_text().split()
            except OSError:  # gone, or no autogroups here
                continue
            if len(group) != 3 or group[0] in groups or int(group[2]) <= 0:
                continue
            groups.add(group[0])
            set_group_niceness(pid, 0)
        for tid in lowered:
            try:
                os.setpriority(os.PRIO_PROCESS, tid, 0)
            except OSError:  # gone, or not ours to raise
                pass
        self.limits = replace(self.limits, nice=0)  # (its next task: nothing to do)
        return True

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            try:
                self.proc.kill()
            except ProcessLookupError:
                pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass

    def close(self) -> None:
        """End the worker at once (SIGKILL to its process group: a retired worker has
        nothing to flush, and an orderly exit of a JAX process takes about a second)."""
        self._setup_value.cancel()  # a setup still to come: its thread ends now
        self.kill()
        self._setup.join(timeout=5)  # its write fails once the process is gone
        for stream in (self.proc.stdin, self.proc.stdout, self._stderr):
            try:
                stream.close()
            except OSError:
                pass
        shutil.rmtree(self.scratch, ignore_errors=True)


class WorkerPool:
    """Hands out fresh workers, one per candidate, keeping the next one warming up
    (``spares=False``: no spare, for a pool that runs a single task).

    Drive a pool from a thread that outlives its workers (the main thread, a Ray task's
    thread): each worker is started by the thread that calls :meth:`get`, and the
    parent-death signal that ends a worker with its design process fires when that
    thread exits.
    """

    def __init__(
        self,
        setup: dict,
        *,
        limits: Limits = Limits(),
        cache_dir="default",
        numeric: dict | None = None,
        spares: bool = True,
        adopt: bool = True,
    ):
        self.setup, self.limits, self.cache_dir = setup, limits, cache_dir
        self.numeric = numeric
        self.spares = spares  # False for a pool that runs one task (no worker to warm)
        #: False: the prestarted worker (:func:`prestart`) is left for another pool
        #: (one driven by another thread, which would have to close it)
        self.adopt = adopt
        self.level = isolation()
        self._spare: Worker | None = None
        self._lock = threading.Lock()
        self.started = 0

    def _new(self, *, first: bool = False) -> Worker:
        """A worker started now (``first``: for the task at hand, not a spare)."""
        self.started += 1
        return Worker(
            self.setup,
            limits=self.limits,
            level=self.level,
            cache_dir=self.cache_dir,
            numeric=self.numeric,
            first=first,
        )

    def _adopt(self) -> Worker | None:
        """The prestarted worker (:func:`prestart`), given this pool's setup, if it was
        started as this pool would start one now (same environment, CPU limit, cache and
        isolation) by this thread; else it is closed and ``None``. The parent-side limits
        (wall time, memory) are the pool's."""
        w = _take_prestarted()
        if w is None:
            return None
        cache_dir = compilation_cache_dir() if self.cache_dir == "default" else self.cache_dir
        env = _environment(w.scratch, self.limits, cache_dir, self.numeric)
        same = w.started_as == _started_as(env, w.scratch, self.level)
        # started by another thread, it would die with that thread (parent-death signal)
        if not same or w.thread != threading.get_ident() or w.proc.poll() is not None:
            w.close()
            return None
        w.limits = self.limits  # the parent-side limits (wall time, memory) are this pool's
        w.provide(self.setup)
        self.started += 1
        return w

    def get(self, *, last: bool = False) -> Worker:
        """A started worker for the next candidate, and the one after it started now
        (it imports Python and JAX and loads the problems while this one works), unless
        ``last``: no task follows (a spare would only take a core from this one)."""
        with self._lock:
            w, self._spare = self._spare, None
        if w is None and self.adopt:
            w = self._adopt()
        if w is None or w.proc.poll() is not None:
            if w is not None:
                w.close()
            w = self._new(first=True)
        if self.spares and not last:
            try:
                spare = self._new()
            except BaseException:
                w.close()
                raise
            with self._lock:
                self._spare = spare
        return w

    def run(
        self, task: dict, on_event=None, *, last: bool = False, cancel=None, clock=None
    ) -> dict:
        """Run ``task`` in a fresh worker and retire the worker afterwards (``last``: no
        spare is started for a task after it; ``cancel``, ``clock``: as for
        :meth:`Worker.request`)."""
        w = self.get(last=last)
        try:
            return w.request(task, on_event, cancel, clock)
        finally:
            w.close()

    def close(self) -> None:
        with self._lock:
            w, self._spare = self._spare, None
        if w is not None:
            w.close()

    def _shared_request(
        self, w: Worker | None, task: dict, forward, last: bool, cancel=None, clock=None
    ) -> tuple[dict, Worker]:
        """``task`` on the shared worker ``w`` (a new one when ``None``): its result and
        the worker to go on with; a worker that fails is closed, and the task retried
        once in a fresh worker if ``w`` had run tasks before."""
        if w is not None:  # it ran tasks before: a failure there gets a fresh worker
            try:
                return w.request(task, forward, cancel, clock), w
            except WorkerFailure:
                w.close()
        w = self.get(last=last)
        try:
            return w.request(task, forward, cancel, clock), w
        except (WorkerFailure, TaskCancelled):
            w.close()
            raise

    def map(
        self,
        tasks: list[dict],
        on_event=None,
        on_done=None,
        *,
        last: bool = False,
        library: bool = False,
        cancel: threading.Event | None = None,
        clock: threading.Event | None = None,
    ) -> list:
        """Run ``tasks`` one after another, each in a fresh worker; a task's slot holds
        its result, or the :class:`WorkerFailure` that ended it (the others still run).
        ``on_event(i, event)`` gets task ``i``'s events as they happen, ``on_done(i,
        outcome)`` its outcome as soon as it is known. ``last``: no task follows these
        (the last one's worker starts no spare).

        ``library``: the tasks run only the library's own code (its templates, never a
        candidate's source), so they share one worker, one after another: no candidate's
        code ever runs in it, and the next task costs no new interpreter. A task that
        ends a worker which ran tasks before it is run again in a fresh one (the
        worker's CPU-time and memory limits are per process: a task alone within them
        is not failed for what the earlier ones used).

        ``cancel``: once set, the running task's worker is killed and
        :class:`TaskCancelled` raised (no outcome for it or the tasks after it);
        ``clock``: the tasks' wall-time limits count from when it is set."""
        if library and any(t.get("task") not in LIBRARY_TASKS for t in tasks):
            raise ValueError(
                f"WorkerPool.map(library=True) runs only {', '.join(sorted(LIBRARY_TASKS))} "
                "tasks (the library's own templates); a candidate's task needs its own worker"
            )
        out = []
        shared = None
        try:
            for i, task in enumerate(tasks):
                if cancel is not None and cancel.is_set():
                    raise TaskCancelled("the tasks were cancelled")
                forward = None if on_event is None else (lambda e, i=i: on_event(i, e))
                final = last and i == len(tasks) - 1
                try:
                    if not library:
                        out.append(self.run(task, forward, last=final, cancel=cancel, clock=clock))
                    else:
                        result, shared = self._shared_request(
                            shared, task, forward, last, cancel, clock
                        )
                        out.append(result)
                except WorkerFailure as e:
                    out.append(e)
                    shared = None  # (closed): the next task gets a fresh one
                if on_done is not None:
                    on_done(i, out[-1])
        finally:
            if shared is not None:
                shared.close()
        return out

    @property
    def description(self) -> dict:
        """How candidates run, for the event log and the report."""
        return {"executor": "local", "isolation": self.level.value, "text": self.level.text}


# -- the run's first worker, started before its setup exists ---------------------------
_PRESTARTED: list[Worker] = []
_PRESTARTED_LOCK = threading.Lock()


def prestart(*, limits: Limits = Limits()) -> None:
    """Start the next :class:`WorkerPool`'s first worker now, before the run's problems
    exist: it imports Python and JAX while this process builds them; the first pool to
    need a worker adopts it (when it would have started it the same way) and sends it
    its setup. Call it from the thread that will drive the pool (see
    :class:`WorkerPool`). One at a time; closed at exit if no pool took it."""
    with _PRESTARTED_LOCK:
        if _PRESTARTED and _PRESTARTED[0].proc.poll() is None:
            return
        for w in _PRESTARTED:
            w.close()
        _PRESTARTED[:] = [Worker(None, limits=limits, first=True)]


def _take_prestarted() -> Worker | None:
    with _PRESTARTED_LOCK:
        return _PRESTARTED.pop() if _PRESTARTED else None


def discard_prestarted() -> None:
    """Close the prestarted worker, if any (a run that will not use it)."""
    w = _take_prestarted()
    if w is not None:
        w.close()


atexit.register(discard_prestarted)
