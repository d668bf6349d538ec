"""After the rounds: the finalist checks of a best design that never reached them, the
verification figures of the final design, and the baseline templates tuned with the
same budget for the report's comparison. Every task runs in a worker of ``pool``
(local or Ray); these functions only send tasks and log what comes back."""

from collections.abc import Callable
from dataclasses import asdict, replace

from ..controllers import TEMPLATES
from ..verdict import Check, CheckKind
from .attempt import AttemptJob
from .history import Attempt
from .settings import DesignSettings
from .worker import WorkerFailure


def verify_late(
    pool, settings: DesignSettings, best: Attempt, emit: Callable, on_event: Callable
) -> Attempt:
    """Run the finalist checks on ``best`` (it failed the averaged ones, so the worker
    skipped them): the attempt with their checks in its verdict, or ``best`` unchanged
    when its worker fails."""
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
    spec = {"source": best.candidate.source, "unit_point": list(best.unit_point)}
    try:
        res = pool.run(
            {"task": "verify", "controller": spec, "job": asdict(job)},
            on_event,
            last=not s.baselines,  # (the baselines' tasks follow)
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
    pool, settings: DesignSettings, templates: tuple, done: set, emit: Callable
) -> None:
    """Tune library templates with the same budget, for the report's comparison (those
    in ``done`` are logged already); a round of tasks, in parallel on Ray."""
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
        }
        for i, name in todo
    ]

    def done(i, res):  # logged as each finishes: a killed run keeps the finished ones
        name = todo[i][1]
        if isinstance(res, WorkerFailure):
            emit("baseline_failed", template=name, reason=str(res))
        else:
            emit("baseline", **{k: v for k, v in res.items() if k != "ok"})

    pool.map(tasks, None, done, last=True, library=True)  # templates: one worker for all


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
