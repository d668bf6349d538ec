"""The settings of a design run: budgets, swarm size, checks, seed, start, workers."""

import numbers
from dataclasses import dataclass

from ..controllers import TEMPLATES
from .cluster import Workers


@dataclass(frozen=True)
class DesignSettings:
    """Budgets and tuning sizes of a design run (every field has a sensible default)."""

    start: str | None = None  # a template name or controller source; None: the family's first
    population: int = 32
    generations: int = 20
    swarms: int = 1  # independent PSO swarms per tune, side by side (restarts; see tune)
    polish_steps: int = 0
    max_attempts: int = 8
    extra_rounds: int = 2  # keep improving this many rounds after the spec is met
    patience: int = 3  # stop after this many rounds without a better J
    wall_time: float | None = None  # seconds
    max_tokens: int | None = None
    max_cost_usd: float | None = None
    sandbox_timeout: float = 900.0  # s: wall-time limit of one candidate's worker
    sandbox_memory_mb: int = 3000  # resident-memory limit of one candidate's worker
    verify: bool = True  # finalist checks: switched model, reference solver, agreement
    precision: str = "float32"  # "float64": finalists are also re-run in float64
    agreement_tolerance: float = 0.05  # fixed-step vs reference-solver J, relative
    baselines: tuple[str, ...] = ("cascaded_pi", "pi_voltage")  # templates tuned for comparison
    retune_near_miss: bool = True  # a second, seeded swarm when the spec is narrowly missed
    seed: int = 0
    workers: Workers = Workers.LOCAL  # "ray": candidate workers as tasks on a Ray cluster
    ray_address: str | None = None  # None: RAY_ADDRESS, else a local Ray instance
    worker_retries: int = 2  # Ray: a task whose worker or node dies is retried this often

    def __post_init__(self):
        try:
            object.__setattr__(self, "workers", Workers(self.workers))
        except ValueError:
            raise ValueError(
                f"DesignSettings: workers must be one of {', '.join(Workers)}, got {self.workers!r}"
            ) from None
        if self.worker_retries < 0:
            raise ValueError("DesignSettings: worker_retries must be >= 0")
        for name in ("population", "generations", "swarms", "max_attempts"):
            value = getattr(self, name)
            if not isinstance(value, numbers.Integral) or isinstance(value, bool):
                raise ValueError(f"DesignSettings: {name} must be an integer, got {value!r}")
            if value < 1:
                raise ValueError(f"DesignSettings: {name} must be >= 1, got {value}")
        if self.start is not None and "\n" not in self.start and self.start not in TEMPLATES:
            raise ValueError(
                f"DesignSettings: start {self.start!r} is neither a template name "
                f"({', '.join(TEMPLATES)}) nor controller source code"
            )
        if self.extra_rounds < 0 or self.patience < 1:
            raise ValueError("DesignSettings: extra_rounds must be >= 0 and patience >= 1")
        if self.precision not in ("float32", "float64"):
            raise ValueError(
                f"DesignSettings: precision must be 'float32' or 'float64', got {self.precision!r}"
            )
        if not 0 < self.agreement_tolerance < 1:
            raise ValueError(
                "DesignSettings: agreement_tolerance must be a fraction in (0, 1), "
                f"got {self.agreement_tolerance}"
            )
