"""The verdict on a design: the conjunction of every check the run made.

A run whose problem carries implementation effects (ADC, sensor noise, PWM; see
:mod:`gencontrol_jax.implementation`) makes every check with them on, and the verdict
says so: ``spec met as implemented (12-bit ADC on v_out, ...; checked on ...)``.

A design run checks a controller on the nominal case and on every member of the
uncertainty batch (the averaged model and the fast fixed-step integrator it was tuned
on), and a finalist also on the switched (PWM) model of a converter, with a tight
adaptive reference solver, optionally in float64, and for agreement between the fast
integrator and the reference solver. :class:`Verdict` holds one :class:`Check` per
check that ran; it says "spec met" only when every one of them passed, and otherwise
names the check that failed and by how much::

    spec not met: fails on the switched model: overshoot 19.8 % (limit 5 %),
    steady-state error 19.1 % (limit 2 %)

:func:`verify` runs the finalist checks on a controller.
"""

import concurrent.futures
import enum
from dataclasses import asdict, dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._threads import with_this_threads_jax_settings
from .integrators import RK4, Diffrax
from .plants import AbstractConverter
from .tuning.problem import Evaluation, Problem, evaluate


class CheckKind(enum.StrEnum):
    """The checks a verdict is made of."""

    NOMINAL = "nominal"
    BATCH = "batch"
    SWITCHED = "switched_model"
    REFERENCE_SOLVER = "reference_solver"
    FLOAT64 = "float64"
    SOLVER_AGREEMENT = "solver_agreement"
    CONTROLLER_COST = "controller_cost"

    @property
    def text(self) -> str:
        return {
            CheckKind.NOMINAL: "the nominal case",
            CheckKind.BATCH: "the uncertainty batch",
            CheckKind.SWITCHED: "the switched model",
            CheckKind.REFERENCE_SOLVER: "the reference solver",
            CheckKind.FLOAT64: "the float64 re-run",
            CheckKind.SOLVER_AGREEMENT: "solver agreement",
            CheckKind.CONTROLLER_COST: "the controller's cost",
        }[self]


# the finalist checks, in the order they run
FINALIST_CHECKS = (
    CheckKind.SWITCHED,
    CheckKind.REFERENCE_SOLVER,
    CheckKind.SOLVER_AGREEMENT,
    CheckKind.FLOAT64,
)


def format_value(value: float, unit: str = "", fraction: bool = False) -> str:
    """``0.198 -> "19.8 %"`` for fractions; ``0.015 s -> "15 ms"``; else ``"3.2 A"``."""
    if not np.isfinite(value):
        return "never" if unit == "s" else f"{value:g}"
    if fraction:
        return f"{100 * value:.3g} %"
    if unit == "s" and abs(value) < 1:
        return f"{1e3 * value:.3g} ms"
    return f"{value:.4g} {unit}".rstrip()


@dataclass(frozen=True)
class Failure:
    """One limit a check failed: measured worst ``value`` against ``limit``."""

    key: str
    text: str  # the limit as the spec states it
    value: float
    limit: float
    unit: str = ""
    fraction: bool = False
    upper: bool = True

    def describe(self) -> str:
        name = self.text.split(" <")[0].split(" >")[0]
        v = format_value(self.value, self.unit, self.fraction)
        lim = format_value(self.limit, self.unit, self.fraction)
        if self.key == "stable":
            return "the closed loop diverged or is unstable"
        return f"{name} {v} (limit {'<' if self.upper else '>'} {lim})"


@dataclass(frozen=True)
class Check:
    """One check of a verdict: did ``kind`` pass, its J, and what failed."""

    kind: CheckKind
    passed: bool
    cost: float | None = None
    failures: tuple[Failure, ...] = ()
    detail: str = ""
    summary: dict | None = None

    def describe(self) -> str:
        if self.passed:
            return f"passes on {self.kind.text}" + (f" ({self.detail})" if self.detail else "")
        parts = [f.describe() for f in self.failures]
        if self.detail:
            parts.append(self.detail)
        return f"fails on {self.kind.text}: " + "; ".join(parts or ["spec not met"])

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Check":
        d = dict(d)
        d["kind"] = CheckKind(d["kind"])
        d["failures"] = tuple(Failure(**f) for f in d.get("failures", ()))
        return cls(**d)


def check_of(kind: CheckKind, ev: Evaluation, detail: str = "") -> Check:
    """A :class:`Check` from an evaluation's spec check."""
    from .objective import QUANTITIES, Quantity

    failures = []
    for key, c in ev.spec.items():
        if c["passed"]:
            continue
        try:
            info = QUANTITIES[Quantity(key.split("[")[0])]
        except ValueError:  # "stable"
            info = None
        failures.append(
            Failure(
                key=key,
                text=c.get("text", key),
                value=float(c["value"]),
                limit=float(c["limit"]),
                unit=c.get("unit", ""),
                fraction=bool(info and info.fraction),
                upper=c.get("kind", "max") == "max",
            )
        )
    solver = int(np.max(np.asarray(ev.metrics.solver_failures)))
    if solver:
        detail = "; ".join(
            x for x in (detail, f"the solver failed in {solver} control periods") if x
        )
    return Check(
        kind=kind,
        passed=ev.passed and not solver,
        cost=float(ev.cost),
        failures=tuple(failures),
        detail=detail,
        summary=ev.summary(),
    )


@dataclass(frozen=True)
class Verdict:
    """Every check a controller went through; ``pending`` lists finalist checks that
    were planned but not run (the controller was not a finalist)."""

    checks: tuple[Check, ...] = ()
    pending: tuple[CheckKind, ...] = field(default_factory=tuple)
    implementation: str = ""  # the effects the checks ran with ("": the ideal loop)

    @property
    def loop(self) -> str:
        """Which loop was judged: ``"as implemented: 12-bit ADC ..."`` or ``"ideal loop"``."""
        return f"as implemented: {self.implementation}" if self.implementation else "ideal loop"

    @property
    def passed(self) -> bool:
        """Spec met: at least one check ran, every check passed, none is pending."""
        return bool(self.checks) and not self.pending and all(c.passed for c in self.checks)

    @property
    def failed(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.passed)

    @property
    def verified(self) -> bool:
        """Did the finalist checks run?"""
        return not self.pending and any(c.kind in FINALIST_CHECKS for c in self.checks)

    def get(self, kind: CheckKind) -> Check | None:
        return next((c for c in self.checks if c.kind is kind), None)

    def with_checks(self, checks, pending=()) -> "Verdict":
        have = {c.kind for c in checks}
        return Verdict(
            tuple(c for c in self.checks if c.kind not in have) + tuple(checks),
            tuple(pending),
            self.implementation,
        )

    def text(self) -> str:
        """One line: ``spec met (...)`` or ``spec not met: fails on ...``; with
        implementation effects ``spec met as implemented (12-bit ADC ...; checked on ...)``."""
        where = f" as implemented ({self.implementation})" if self.implementation else ""
        if self.passed:
            names = ", ".join(c.kind.text.removeprefix("the ") for c in self.checks)
            if where:
                return f"spec met{where[:-1]}; checked on {names})"
            return f"spec met (checked on {names})"
        if self.failed:
            return f"spec not met{where}: " + "; ".join(c.describe() for c in self.failed)
        if self.pending:
            return (
                f"averaged checks passed{where}; not verified ("
                + ", ".join(k.text.removeprefix("the ") for k in self.pending)
                + " not run)"
            )
        return "not checked"

    def to_dict(self) -> dict:
        return {
            "passed": self.passed,
            "text": self.text(),
            "checks": [c.to_dict() for c in self.checks],
            "pending": [k.value for k in self.pending],
            "implementation": self.implementation,
        }

    @classmethod
    def from_dict(cls, d: dict | None) -> "Verdict":
        if not d:
            return cls()
        return cls(
            tuple(Check.from_dict(c) for c in d.get("checks", ())),
            tuple(CheckKind(k) for k in d.get("pending", ())),
            d.get("implementation", ""),
        )


def averaged_verdict(ev_nominal: Evaluation, ev_batch: Evaluation | None, *, finalist_checks=()):
    """The verdict of the search's own checks (nominal, batch), with ``finalist_checks``
    still pending."""
    checks = [check_of(CheckKind.NOMINAL, ev_nominal)]
    if ev_batch is not None:
        checks.append(check_of(CheckKind.BATCH, ev_batch))
    return Verdict(tuple(checks), tuple(finalist_checks), ev_nominal.implementation)


def planned_checks(nominal_problem: Problem, *, precision: str = "float32") -> tuple:
    """The finalist checks a run makes on this problem."""
    out = []
    if _switched_twin(nominal_problem.plants) is not None:
        out.append(CheckKind.SWITCHED)
    out += [CheckKind.REFERENCE_SOLVER, CheckKind.SOLVER_AGREEMENT]
    if precision == "float64":
        out.append(CheckKind.FLOAT64)
    return tuple(out)


def _switched_twin(plants):
    """The switched model of an averaged converter (``None`` for any other plant, and for
    a plant that already is the switched model)."""
    if not isinstance(plants, AbstractConverter):
        return None
    twin = plants.switched()
    return None if type(twin) is type(plants) else twin


def to_float64(tree):
    """Every floating array of ``tree`` as float64 (call inside ``jax.enable_x64``)."""
    return jax.tree.map(lambda a: a.astype(jnp.float64) if eqx.is_inexact_array(a) else a, tree)


def verify(
    nominal_problem: Problem,
    controller,
    *,
    batch_problem: Problem | None = None,
    fast_nominal: Evaluation | None = None,
    precision: str = "float32",
    reference=None,
    switched_substeps: int = 2,
    agreement_tolerance: float = 0.05,
) -> list[Check]:
    """The finalist checks of ``controller``.

    - **switched model** (converters): the PWM twin of the plant on the batch (or the
      nominal case), RK4 with ``switched_substeps`` per switch interval;
    - **reference solver**: the nominal case with an adaptive diffrax solve
      (``reference``, default Tsit5 at rtol = atol = 1e-6); a solve that fails in any
      period fails the check;
    - **solver agreement**: the fast fixed-step J against the reference solver's J; a
      relative difference above ``agreement_tolerance`` (5 %) or a different spec
      verdict means the step is too coarse for this controller, and fails;
    - **float64** (``precision="float64"``): nominal and batch re-run with every
      array in float64; fails if the spec fails there or J moves by more than
      ``agreement_tolerance``.
    """
    checks = []
    target = batch_problem or nominal_problem
    twin = _switched_twin(target.plants)
    ref_int = reference or Diffrax(rtol=1e-6, atol=1e-6)
    # The switched model and the reference solve are independent programs: traced,
    # compiled and run in two threads (on a first run their compile is most of the
    # check; XLA compiles and runs outside the interpreter's lock).
    in_this_thread = with_this_threads_jax_settings(evaluate)
    with concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="verify") as pool:
        switched = None
        if twin is not None:
            switched_problem = target.replace(
                plants=twin, integrator=RK4(substeps=switched_substeps)
            )
            switched = pool.submit(in_this_thread, switched_problem, controller)
        ref = pool.submit(in_this_thread, nominal_problem.replace(integrator=ref_int), controller)
        fast = fast_nominal or evaluate(nominal_problem, controller)
        if switched is not None:
            checks.append(check_of(CheckKind.SWITCHED, switched.result()))
        ev_ref = ref.result()
    checks.append(check_of(CheckKind.REFERENCE_SOLVER, ev_ref))
    rel = abs(ev_ref.cost - fast.cost) / max(abs(fast.cost), 1e-9)
    same = ev_ref.passed == fast.passed
    detail = (
        f"fixed-step J {fast.cost:.4g} vs reference-solver J {ev_ref.cost:.4g} "
        f"({100 * rel:.2g} % apart, tolerance {100 * agreement_tolerance:g} %)"
    )
    if not same:
        detail += "; the spec verdicts differ"
    if rel > agreement_tolerance or not same:
        detail += ": the fixed integration step is too coarse for this controller"
    checks.append(
        Check(
            CheckKind.SOLVER_AGREEMENT,
            passed=rel <= agreement_tolerance and same,
            cost=ev_ref.cost,
            detail=detail,
        )
    )
    if precision == "float64":
        checks.append(_float64_check(target, controller, agreement_tolerance))
    return checks


def _float64_check(problem: Problem, controller, tolerance: float) -> Check:
    ev32 = evaluate(problem, controller)
    with jax.enable_x64(True):
        p64, c64 = to_float64((problem, controller))
        ev64 = evaluate(p64, c64)
    rel = abs(ev64.cost - ev32.cost) / max(abs(ev32.cost), 1e-9)
    check = check_of(CheckKind.FLOAT64, ev64, f"J {ev64.cost:.6g} vs float32 {ev32.cost:.6g}")
    if rel > tolerance:
        return Check(
            CheckKind.FLOAT64,
            False,
            ev64.cost,
            check.failures,
            check.detail + f" ({100 * rel:.2g} % apart, tolerance {100 * tolerance:g} %)",
            check.summary,
        )
    return check
