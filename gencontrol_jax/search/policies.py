"""Upper-level policies: ``propose(history, context) -> [Candidate]``.

- :class:`RulePolicy`, the offline default: a knowledge-driven mapping from the
  diagnosis of the current best structure to a structural move over the template
  library; it emits source code, exactly like a language model, so its candidates
  take the same path through the sandbox.
- :class:`LLMPolicy` (``llm.py``): a language model through litellm.
"""

import abc
import re
from dataclasses import dataclass

from ..controllers import TEMPLATES, Structure, template_source
from ..plants import (
    AbstractBoost,
    AbstractConverter,
    AbstractLTI,
    AbstractMotorDrive,
    AbstractPlant,
    Topology,
)
from .diagnosis import Diagnosis, Finding
from .history import Attempt, Candidate, History


@dataclass(frozen=True)
class DesignContext:
    """What a policy may know about the task (all host data, no JAX objects)."""

    plant_description: str
    plant_class: str
    plant_type: type[AbstractPlant]
    measurements: tuple[str, ...]
    input_name: str
    input_bounds: tuple[float, float]
    control_period: float
    scenario_description: str
    nominal: dict
    spec_text: str
    templates: tuple[str, ...]
    physics: str = ""  # the plant's equations and signals with units
    initial: str = ""  # the initial state of the runs
    batch: str = ""  # the uncertainty batch: which values vary, over what ranges


class AbstractPolicy(abc.ABC):
    name: str = "policy"

    @abc.abstractmethod
    def propose(self, history: History, context: DesignContext) -> list[Candidate]:
        """Candidates for the next round (empty: no further move)."""

    def settings(self) -> dict:
        """What a resumed run needs to rebuild this policy (recorded in the run's config;
        never a secret). Empty for the offline policies."""
        return {}

    def usage(self) -> dict:
        """Token and cost accounting so far (zero for offline policies)."""
        return {
            "calls": 0,
            "fresh_calls": 0,
            "cached_calls": 0,
            "failed_calls": 0,
            "prompt_tokens": 0,
            "completion_tokens": 0,
            "cost_usd": 0.0,
            "unpriced_calls": 0,
        }


# the structure of each template, by the class name an attempt records
STRUCTURE: dict[str, Structure] = {cls.__name__: cls.structure for cls in TEMPLATES.values()}
SMC_LADDER = ["smc", "smc_boundary_layer", "adaptive_smc", "super_twisting"]
LINEAR_LADDER = ["pi", "pid", "lead_lag", "pid_rolloff", "double_lead"]
LINEAR_WHY = {
    "pid": "derivative action adds phase lead near crossover, so the loop can cross over "
    "faster with the same phase margin (and stabilise a second-order unstable plant)",
    "lead_lag": "a lead section places its phase maximum at the crossover independently "
    "of the integral lag (a PID's lead is tied to its integral and derivative corners)",
    "pid_rolloff": "a PID on the error behind a double roll-off pole: derivative phase at "
    "crossover with the high-frequency gain bounded (noise, unmodelled lags)",
    "double_lead": "two lead sections give up to twice the phase of one (high phase-margin "
    "specs, an unstable pole to cross over above)",
}


def _template_for(class_name: str) -> str | None:
    return next((k for k, v in TEMPLATES.items() if v.__name__ == class_name), None)


def default_start(plant: AbstractPlant | type[AbstractPlant]) -> str:
    """The first rung of the plant family's ladder: the paper's plain SMC on a boost
    (the loop evolves it), a voltage-mode PI on any other converter, a PI on a linear
    plant or a drive; otherwise the first template that applies."""
    from ..controllers import templates_for

    kind = plant if isinstance(plant, type) else type(plant)
    if issubclass(kind, AbstractBoost):
        return "smc"
    if issubclass(kind, AbstractConverter):
        return "pi_voltage"
    if issubclass(kind, (AbstractLTI, AbstractMotorDrive)):
        return "pi"
    fits = templates_for(kind)
    if not fits:
        raise ValueError(f"no template in the library applies to {kind.__name__}")
    return fits[0]


def _current_loop_why(kind: type[AbstractPlant]) -> str:
    if issubclass(kind, AbstractConverter) and kind.topology is not Topology.BUCK:
        return (
            f"the duty-to-voltage path of a {kind.topology.value.replace('_', '-')} has a "
            "right-half-plane zero: close a fast inner current loop and set its reference "
            "from the voltage error (with the load feed-forward)"
        )
    return (
        "an inner current loop turns the LC filter into a first-order current source, so "
        "the voltage loop crosses over faster with phase margin in hand, and clips the "
        "inductor current at start-up"
    )


class RulePolicy(AbstractPolicy):
    """Offline structural search driven by the diagnosis (no network, deterministic).

    From the current best attempt it picks the first applicable move not tried yet (and
    when the best has none left, from the best of the next-best structures, up to
    ``pool_size`` branches):

    1. ``unstable`` -> cascaded PI (inner current loop: the voltage path of a boost is
       non-minimum phase);
    2. ``chattering`` on a sign-switching law -> boundary layer ``sat(s / phi)``;
    3. ``steady_state_error`` or ``mismatch_sensitive`` -> integral / adaptive action:
       the adaptive SMC for the sliding-mode family, the cascaded PI otherwise;
    4. the next rung of the sliding-mode ladder (boundary layer -> adaptive law ->
       super-twisting), in the improvement rounds after the spec is met too;
    5. ``gain_at_bound`` -> the same structure with the saturated gains' search range
       widened tenfold (a source edit of its ``Bound``);
    6. the classical cascaded PI.
    """

    name = "rules"

    def __init__(self, pool_size: int = 3, n_candidates: int = 1):
        if pool_size < 1 or n_candidates < 1:
            raise ValueError("RulePolicy: pool_size >= 1 and n_candidates >= 1")
        self.pool_size, self.n_candidates = pool_size, n_candidates

    def settings(self) -> dict:
        return {"pool_size": self.pool_size, "n_candidates": self.n_candidates}

    def propose(self, history: History, context: DesignContext) -> list[Candidate]:
        """Up to ``n_candidates`` untried moves: the best branch's first, then the next
        moves of the same branch and of the next-best structures (a round's candidates
        are tuned together, in parallel on a cluster)."""
        if history.best is None:
            return self._fallback(history, context)
        tried = history.tried_sources()
        out: list[Candidate] = []
        # the best branch first; when it has no untried move, the next-best structures
        for branch in history.pool(self.pool_size):
            for move, source, why in self._moves(branch, context):
                if source in tried or any(c.source == source for c in out):
                    continue
                out.append(
                    Candidate(
                        source=source, rationale=why, origin="rules", parent=branch.id, move=move
                    )
                )
                if len(out) == self.n_candidates:
                    return out
        return out

    def _fallback(self, history: History, context: DesignContext) -> list[Candidate]:
        tried = history.tried_sources()
        order = ("pid", "lead_lag", "motor_cascade")
        if issubclass(context.plant_type, AbstractConverter):
            order = ("cascaded_pi", "smc_boundary_layer", "pid_voltage")
        for name in (n for n in order if n in context.templates):
            src = template_source(name)
            if src not in tried:
                return [
                    Candidate(
                        src,
                        f"no candidate has worked yet: fall back to the {name} template",
                        "rules",
                        None,
                        "fallback",
                    )
                ]
        return []

    def _moves(self, best: Attempt, context: DesignContext):
        """Applicable moves, best first, as ``(move, source, rationale)``."""
        d: Diagnosis = best.diagnosis
        structure = STRUCTURE.get(best.class_name, Structure.OTHER)
        name = _template_for(best.class_name)
        kind = context.plant_type
        boost_like = issubclass(kind, AbstractBoost) and "cascaded_pi" in context.templates
        converter = issubclass(kind, AbstractConverter) and "cascaded_pi" in context.templates
        if (
            converter
            and not boost_like
            and (d.has(Finding.UNSTABLE) or not d.passed)
            and structure in (Structure.VOLTAGE_MODE, Structure.OPEN_LOOP, Structure.OTHER)
        ):
            f = d.facts[0] if d.facts else None
            yield (
                "inner current loop",
                template_source("cascaded_pi"),
                f"{best.class_name}: {f.detail if f else 'spec not met'}; "
                + _current_loop_why(kind),
            )
        if d.has(Finding.UNSTABLE) and boost_like:
            yield (
                "inner current loop",
                template_source("cascaded_pi"),
                f"{best.class_name} diverged ({d.fact(Finding.UNSTABLE).detail}); an inner "
                "current loop with a PI voltage loop avoids the boost's right-half-plane zero",
            )
        if d.has(Finding.CHATTERING) and best.class_name in ("SMC",):
            f = d.fact(Finding.CHATTERING)
            yield (
                "boundary layer",
                template_source("smc_boundary_layer"),
                f"chattering: {f.detail}; a boundary layer sat(s/phi) replaces sign(s) so the "
                "law is linear inside |s| < phi",
            )
        if (d.has(Finding.STEADY_STATE_ERROR) or d.has(Finding.MISMATCH_SENSITIVE)) and converter:
            f = d.fact(Finding.STEADY_STATE_ERROR) or d.fact(Finding.MISMATCH_SENSITIVE)
            smc = structure is Structure.SLIDING_MODE
            if smc and boost_like and best.class_name != "AdaptiveSMC":
                yield (
                    "adaptive law",
                    template_source("adaptive_smc"),
                    f"{f.name}: {f.detail}; an adaptive load-current estimate (integral "
                    "action) and an adaptive switching gain make the law robust to the load "
                    "and parameter mismatch",
                )
            if structure in (Structure.VOLTAGE_MODE, Structure.OPEN_LOOP, Structure.SLIDING_MODE):
                yield (
                    "integral current loop",
                    template_source("cascaded_pi"),
                    f"{f.name}: {f.detail}; a cascaded PI integrates the voltage error and "
                    "closes a fast inner current loop",
                )
        if structure is Structure.SLIDING_MODE and boost_like and name in SMC_LADDER:
            ess = d.specs.get("steady_state_error", {}).get("worst", 0.0)
            for nxt in SMC_LADDER[SMC_LADDER.index(name) + 1 :]:
                why = {
                    "smc_boundary_layer": "chattering of the sign law",
                    "adaptive_smc": (
                        f"the remaining steady-state error ({ess:.2%}) and the "
                        f"sensitivity to mismatch (J {d.cost:.3g} over the batch) "
                        "of a fixed-gain surface without integral action"
                    ),
                    "super_twisting": "the reaching-law transients: a continuous second-order "
                    "sliding mode",
                }[nxt]
                yield (
                    "improve",
                    template_source(nxt),
                    f"spec {'met' if d.passed else 'not met'}; address {why}",
                )
        linear = structure is Structure.LINEAR
        if (
            linear
            and "motor_cascade" in context.templates
            and (not d.passed or d.has(Finding.SATURATED))
        ):
            over = d.specs.get("peak_current", {})
            yield (
                "inner current loop",
                template_source("motor_cascade"),
                f"{best.class_name} on the armature voltage "
                + (
                    f"drives the current to {over['worst']:.3g} A (limit {over['limit']:g} A)"
                    if over and not over["passed"]
                    else "saturates the drive"
                )
                + "; a cascade with an inner current loop clips its current reference at the "
                "drive's limit and cancels the armature pole",
            )
        if linear and not d.passed and d.has(Finding.OVERSHOOT) and name != "pid_2dof":
            f = d.fact(Finding.OVERSHOOT)
            yield (
                "setpoint weighting",
                template_source("pid_2dof"),
                f"{f.detail}: with the margins in hand, weight the setpoint in the "
                "proportional term (2-DOF PID) so reference steps do not kick the loop; "
                "the feedback loop and its margins are unchanged",
            )
        if linear and name in LINEAR_LADDER and not d.passed:
            failing = [k for k, v in d.specs.items() if not v["passed"]]
            for nxt in LINEAR_LADDER[LINEAR_LADDER.index(name) + 1 :]:
                if nxt in context.templates:
                    yield (
                        "add phase lead",
                        template_source(nxt),
                        f"{best.class_name} misses {', '.join(failing) or 'the spec'} "
                        f"(J {d.cost:.3g}); {LINEAR_WHY[nxt]}",
                    )
        if d.has(Finding.GAIN_AT_BOUND) and name is not None:
            widened, names = _widen_bounds(best.candidate.source, best)
            if names:
                yield (
                    "widen bounds",
                    widened,
                    f"tuned gains {', '.join(names)} sit at their search bounds; widen those "
                    "ranges tenfold and retune the same structure",
                )
        if converter:
            yield (
                "improve",
                template_source("cascaded_pi"),
                "try the classical average-current-mode cascade",
            )
        if converter and not boost_like and not d.passed and "pid_voltage" in context.templates:
            yield (
                "add phase lead",
                template_source("pid_voltage"),
                f"{best.class_name} misses the spec (J {d.cost:.3g}); derivative action on the "
                "output adds phase lead at the LC resonance in a single voltage loop",
            )


_BOUND = re.compile(r'"(?P<name>\w+)":\s*Bound\((?P<lo>[-+0-9.eE]+),\s*(?P<hi>[-+0-9.eE]+)')


def _widen_bounds(source: str, best: Attempt) -> tuple[str, list[str]]:
    """Widen the Bound of every gain whose tuned unit coordinate is within 1 % of an end."""
    names = []
    units = dict(zip(best.gains, best.unit_point))

    def edit(m):
        name, lo, hi = m["name"], float(m["lo"]), float(m["hi"])
        z = units.get(name)
        if z is None or 0.01 <= z <= 0.99:
            return m.group(0)
        names.append(name)
        if z > 0.99:
            hi = hi * 10 if hi > 0 else hi + 10 * (hi - lo)
        else:
            lo = lo / 10 if lo > 0 else lo - 10 * (hi - lo)
        return f'"{name}": Bound({lo:g}, {hi:g}'

    return _BOUND.sub(edit, source), names
