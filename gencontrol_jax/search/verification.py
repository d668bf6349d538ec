"""After the rounds: the finalist checks of a best design that never reached them, the
verification figures of the final design, and the baseline templates tuned with the
same budget for the report's comparison. Every task runs in a worker of ``pool``
(local or Ray); these functions only send tasks and log what comes back."""

import threading
from collections.abc import Callable
from dataclasses import asdict, replace

from ..controllers import TEMPLATES
from ..verdict import Check, CheckKind
from .attempt import AttemptJob
from .history import Attempt
from .settings import DesignSettings
from .worker import Limits, TaskCancelled, WorkerFailure, WorkerPool


def verify_late(
    pool,
    settings: DesignSettings,
    best: Attempt,
    emit: Callable,
    on_event: Callable,
    *,
    last: bool = True,
) -> Attempt:
    """Run the finalist checks on ``best`` (it failed the averaged ones, so the worker
    skipped them): the attempt with their checks in its verdict, or ``best`` unchanged
    when its worker fails (``last``: no task follows on ``pool``)."""
    s = settings
    job = AttemptJob(
        source=best.candidate.source,
        aid=best.id,
        seed=s.seed,
        population=s.population,
        generations=s.generations,
        precision=s.precision,
        agreement_tolerance=s.agreement_tolerance,
    )
    spec = best.controller_spec()
    try:
        res = pool.run(
            {"task": "verify", "controller": spec, "job": asdict(job)},
            on_event,
            last=last,
        )
    except WorkerFailure as e:
        emit("check", id=best.id, ok=False, stage="verification", reason=str(e))
        return best
    if not res.get("ok"):
        return best
    checks = [Check.from_dict(c) for c in res["checks"]]
    best = replace(best, diagnosis=best.diagnosis.with_checks(checks))
    emit("attempt_verified", attempt=best.to_dict())
    return best


def tune_baselines(
    pool,
    settings: DesignSettings,
    templates: tuple,
    done: set,
    emit: Callable,
    cancel: threading.Event | None = None,
    clock: threading.Event | None = None,
) -> None:
    """Tune library templates with the same budget, for the report's comparison (those
    in ``done`` are logged already); a round of tasks, in parallel on Ray (``cancel``,
    ``clock``: see :meth:`WorkerPool.map`, local pools only)."""
    asked = settings.baselines
    # boost baselines on another plant: that plant's first two templates instead
    names = [n for n in asked if n in templates] or (list(templates[:2]) if asked else [])
    todo = [(i, n) for i, n in enumerate(names) if n not in done and n in TEMPLATES]
    tasks = [
        {
            "task": "baseline",
            "template": name,
            "seed": settings.seed,
            "offset": 10_000 + i,
            "population": settings.population,
            "generations": settings.generations,
            "swarms": settings.swarms,
        }
        for i, name in todo
    ]

    def done(i, res):  # logged as each finishes: a killed run keeps the finished ones
        name = todo[i][1]
        if isinstance(res, WorkerFailure):
            emit("baseline_failed", template=name, reason=str(res))
        else:
            emit("baseline", **{k: v for k, v in res.items() if k != "ok"})

    more = {k: v for k, v in (("cancel", cancel), ("clock", clock)) if v is not None}
    pool.map(tasks, None, done, last=True, library=True, **more)  # one worker for all


#: the comparison templates' worker's niceness while the rounds run: its group gets
#: ~10 % of a core that the candidates' workers keep busy (kernel weights 110 : 1024),
#: all of one they leave idle (they compile on one core most of a first run)
BASELINE_NICENESS = 10


class BaselinesBeside:
    """The comparison templates tuned while the design rounds run: a thread of its own
    drives a local pool of its own (one worker, library code only: the templates
    never depend on the design), at niceness :data:`BASELINE_NICENESS`. A design worker
    compiles on one core most of a first run; the templates' worker takes the other.

    ``emit`` must be safe to call from another thread. :meth:`join` (the rounds and
    the final checks done) gives the templates' worker the candidates' priority back
    and starts its wall-time limits (until then it waits for CPU time on purpose),
    waits for the templates and raises what their thread raised; :meth:`cancel` kills
    their worker (a run that ends with an error)."""

    def __init__(
        self,
        setup: dict,
        limits: Limits,
        settings: DesignSettings,
        templates: tuple,
        done: set,
        emit: Callable,
    ):
        self._cancel = threading.Event()
        self._rounds_over = threading.Event()
        self._pool: WorkerPool | None = None
        self._lock = threading.Lock()
        self._error: BaseException | None = None
        args = (setup, limits, settings, templates, done, emit)
        # (a daemon: a process that exits without join() does not wait for it; its
        # worker dies with this thread, by the parent-death signal)
        self._thread = threading.Thread(
            target=self._tune, args=args, name="gencontrol-baselines", daemon=True
        )
        self._thread.start()

    def _tune(self, setup, limits, settings, templates, done, emit) -> None:
        # its workers are started by this thread (they die with it); the run's
        # prestarted worker is the design pool's, not this one's
        with self._lock:  # (join() either sees this pool or this sees the rounds over)
            nice = 0 if self._rounds_over.is_set() else BASELINE_NICENESS
            limits = replace(limits, nice=nice)
            pool = self._pool = WorkerPool(setup, limits=limits, spares=False, adopt=False)
        try:
            tune_baselines(pool, settings, templates, done, emit, self._cancel, self._rounds_over)
        except TaskCancelled:
            pass
        except BaseException as e:
            self._error = e
        finally:
            pool.close()

    def join(self) -> None:
        with self._lock:
            if self._pool is not None:  # a worker started from now on: normal priority
                self._pool.limits = replace(self._pool.limits, nice=0)
            self._rounds_over.set()  # (a running one gets it back: the request's clock)
        self._thread.join()
        if self._error is not None:
            raise self._error

    def cancel(self) -> None:
        self._cancel.set()
        self._thread.join()


def verification_of(best: Attempt | None) -> dict:
    """The finalist checks of ``best`` as ``{kind: {"J", "passed", "summary", ...}}``."""
    if best is None:
        return {}
    out = {}
    for c in best.diagnosis.verdict.checks:
        if c.kind in (CheckKind.NOMINAL, CheckKind.BATCH):
            continue
        out[c.kind.value] = {
            "J": c.cost,
            "passed": c.passed,
            "summary": c.summary,
            "text": c.describe(),
        }
    return out
