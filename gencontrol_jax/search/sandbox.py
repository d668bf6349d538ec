"""Untrusted controller code: the public face of the containment layers.

- :func:`check_source` / :func:`load_controller_class` (:mod:`.restricted`): the
  capability allow-list (:mod:`.capabilities`), enforced by RestrictedPython's
  compile-time transformation and guarded attribute access;
- :func:`smoke_test`: the candidate check (load, construct, one control step, short
  simulations) in a worker process (:mod:`.worker`), with limits and OS isolation
  where available;
- the design loop runs everything a candidate touches (tuning, evaluation,
  verification, the report's waveforms) in such workers too.

Every failure is a :class:`CheckResult` with a one-line reason; nothing raises into the
design loop.
"""

from .restricted import CheckResult as CheckResult
from .restricted import SandboxError as SandboxError
from .restricted import check_source as check_source
from .restricted import load_controller_class as load_controller_class
from .worker import Limits, Worker, WorkerFailure


def smoke_test(
    source: str,
    plant,
    scenario,
    nominal: dict,
    *,
    timeout: float = 120.0,
    memory_mb: int = 3000,
    smoke_periods: int = 400,
    n_gain_sets: int = 4,
    cache_dir="default",
) -> CheckResult:
    """Static check, then load + trace + short simulations in a worker with limits."""
    from ..tuning import Problem

    static = check_source(source)
    if not static.ok:
        return static
    setup = {
        "problems": {"nominal": Problem.build(plant, scenario), "batch": None},
        "nominal": nominal,
    }
    worker = Worker(
        setup,
        limits=Limits(wall_time=timeout, memory_mb=memory_mb),
        cache_dir=cache_dir,
        first=True,  # its task follows at once
    )
    try:
        res = worker.request(
            {
                "task": "smoke",
                "source": source,
                "periods": smoke_periods,
                "n_gain_sets": n_gain_sets,
            }
        )
    except WorkerFailure as e:
        return CheckResult(False, str(e), "smoke", static.class_name)
    finally:
        worker.close()
    return CheckResult(
        bool(res.get("ok")),
        str(res.get("reason", "")),
        "smoke",
        static.class_name,
        res.get("info"),
    )
