"""Feedback interpretation: from metrics, J's terms and the verdict to a structured diagnosis.

The diagnosis is what the upper level reasons on. It lists every spec limit with
its value and margin (nominal and worst case over the uncertainty batch), J's terms
(what each measured, its weight and its share of J), the verdict of every check that
ran (:mod:`gencontrol_jax.verdict`), and a set of typed **findings**
(:class:`Finding`), each with the numbers that triggered it:

- ``unstable``: a run diverged (nominal or any batch member);
- ``steady_state_error``: worst steady-state error above half its limit;
- ``overshoot`` / ``undershoot``: a start-up or reference-step excursion above 80 %
  of its limit (undershoot: of the overshoot limit when it has none);
- ``disturbance_peak``: the peak deviation after a disturbance above 80 % of its limit;
- ``chattering``: mean |input change| per period above ``chattering_fraction`` of
  J's chattering scale (0.5 of a 1 % duty step for a converter), or an
  effort-activity limit failed;
- ``slow_settling`` / ``slow_recovery``: settling after a reference change / recovery
  after a disturbance slower than its limit (without one: ``slow_fraction`` of the
  segment), or never settling;
- ``saturated``: the input was saturated for more than 2 % of the time;
- ``peak_current``: a peak-current limit failed;
- ``mismatch_sensitive``: the batch worst J is more than ``mismatch_ratio`` times the
  nominal J, or the batch fails a spec the nominal case meets;
- ``gain_at_bound``: a tuned gain sits within 1 % of its search bound;
- ``dominant_term``: one term of J is more than half of it;
- ``low_phase_margin`` / ``low_gain_margin`` / ``high_sensitivity`` / ``slow_poles``:
  a frequency-domain limit of the spec fails (from the loop's linear analysis);
- ``linear_unstable``: the linearised closed loop has a pole outside the unit circle;
- ``fails_switched_model`` / ``fails_reference_solver`` / ``fails_float64``: a
  finalist check failed, with the limits it failed and by how much;
- ``solver_mismatch``: the fast fixed-step integrator and the reference solver
  disagree beyond the stated tolerance (the step is too coarse for the controller).
"""

import enum
from dataclasses import dataclass, field, replace

import numpy as np

from ..tuning import Evaluation
from ..verdict import Check, CheckKind, Verdict, averaged_verdict, format_value


class Finding(enum.StrEnum):
    """A typed finding of the diagnosis (shared by diagnosis, rules and prompts)."""

    UNSTABLE = "unstable"
    STEADY_STATE_ERROR = "steady_state_error"
    OVERSHOOT = "overshoot"
    UNDERSHOOT = "undershoot"
    DISTURBANCE_PEAK = "disturbance_peak"
    CHATTERING = "chattering"
    SLOW_SETTLING = "slow_settling"
    SLOW_RECOVERY = "slow_recovery"
    SATURATED = "saturated"
    PEAK_CURRENT = "peak_current"
    MISMATCH_SENSITIVE = "mismatch_sensitive"
    GAIN_AT_BOUND = "gain_at_bound"
    DOMINANT_TERM = "dominant_term"
    LOW_PHASE_MARGIN = "low_phase_margin"
    LOW_GAIN_MARGIN = "low_gain_margin"
    HIGH_SENSITIVITY = "high_sensitivity"
    SLOW_POLES = "slow_poles"
    LINEAR_UNSTABLE = "linear_unstable"
    FAILS_SWITCHED_MODEL = "fails_switched_model"
    FAILS_REFERENCE_SOLVER = "fails_reference_solver"
    FAILS_FLOAT64 = "fails_float64"
    SOLVER_MISMATCH = "solver_mismatch"
    TOO_COSTLY = "too_costly"  # more operations per step than the spec allows


CHECK_FINDINGS = {
    CheckKind.SWITCHED: Finding.FAILS_SWITCHED_MODEL,
    CheckKind.REFERENCE_SOLVER: Finding.FAILS_REFERENCE_SOLVER,
    CheckKind.FLOAT64: Finding.FAILS_FLOAT64,
    CheckKind.SOLVER_AGREEMENT: Finding.SOLVER_MISMATCH,
    CheckKind.CONTROLLER_COST: Finding.TOO_COSTLY,
}


@dataclass(frozen=True)
class Fact:
    name: Finding
    detail: str
    value: float

    def __post_init__(self):
        object.__setattr__(self, "name", Finding(self.name))


@dataclass(frozen=True)
class Diagnosis:
    passed: bool
    nominal_passed: bool
    cost: float
    specs: dict
    facts: tuple[Fact, ...] = field(default_factory=tuple)
    terms: tuple[dict, ...] = field(default_factory=tuple)
    verdict: Verdict = field(default_factory=Verdict)
    features: tuple[str, ...] = ()  # compact waveform features (waveform_features)

    def has(self, name: Finding | str) -> bool:
        return any(f.name == Finding(name) for f in self.facts)

    def fact(self, name: Finding | str) -> Fact | None:
        return next((f for f in self.facts if f.name == Finding(name)), None)

    def with_checks(self, checks: list[Check]) -> "Diagnosis":
        """The diagnosis after the finalist checks: the verdict is the conjunction of
        every check, and each failed finalist check becomes a finding."""
        verdict = self.verdict.with_checks(checks)
        facts = [f for f in self.facts if f.name not in CHECK_FINDINGS.values()]
        for c in checks:
            if not c.passed and c.kind in CHECK_FINDINGS:
                facts.append(Fact(CHECK_FINDINGS[c.kind], c.describe(), float(c.cost or 0.0)))
        return replace(self, verdict=verdict, passed=verdict.passed, facts=tuple(facts))

    def with_cost_check(self, check: Check) -> "Diagnosis":
        """The diagnosis with the controller-cost check added (finalist checks, if
        planned, still pending)."""
        verdict = self.verdict.with_checks([check], pending=self.verdict.pending)
        facts = [f for f in self.facts if f.name is not Finding.TOO_COSTLY]
        if not check.passed:
            facts.append(Fact(Finding.TOO_COSTLY, check.describe(), float(check.cost or 0.0)))
        return replace(self, verdict=verdict, passed=verdict.passed, facts=tuple(facts))

    def to_dict(self) -> dict:
        return {
            "passed": self.passed,
            "nominal_passed": self.nominal_passed,
            "cost": self.cost,
            "specs": self.specs,
            "facts": [
                {"name": f.name.value, "detail": f.detail, "value": f.value} for f in self.facts
            ],
            "terms": list(self.terms),
            "verdict": self.verdict.to_dict(),
            "features": list(self.features),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Diagnosis":
        return cls(
            passed=d["passed"],
            nominal_passed=d["nominal_passed"],
            cost=d["cost"],
            specs=d["specs"],
            facts=tuple(Fact(**f) for f in d["facts"]),
            terms=tuple(d.get("terms", ())),
            verdict=Verdict.from_dict(d.get("verdict")),
            features=tuple(d.get("features", ())),
        )

    def term_lines(self) -> list[str]:
        """J's terms, largest first: ``- settling_time: 0.562 (47 % of J; weight 1, ...)``."""
        rows = sorted(self.terms, key=lambda r: -abs(r["contribution"]))
        out = []
        for r in rows:
            if abs(r["contribution"]) < 1e-6 * max(abs(self.cost), 1e-12):
                continue
            out.append(
                f"- {r['term']}: {r['contribution']:.4g} ({100 * r['share']:.0f} % of J; "
                f"weight {r['weight']:g} x {r['normalised']:.3g} {r.get('scale', '')})".rstrip()
            )
        return out

    def to_text(self) -> str:
        lines = [f"J = {self.cost:.4g}; {self.verdict.text()}."]
        for name, s in self.specs.items():
            lines.append(
                f"- {s.get('text', name)}: nominal {s['nominal']:.4g}, worst over batch "
                f"{s['worst']:.4g}, limit {s['limit']:.4g} -> {'pass' if s['passed'] else 'FAIL'}"
                f" (margin {s['margin']:+.1%})"
            )
        if self.terms:
            lines.append("J by term (the terms sum to J):")
            lines += self.term_lines()
        if self.features:
            lines.append("Waveform features:")
            lines += list(self.features)
        if self.facts:
            lines.append("Findings:")
            lines += [f"- {f.name.value}: {f.detail}" for f in self.facts]
        else:
            lines.append("Findings: none beyond the numbers above.")
        return "\n".join(lines)


def diagnose(
    nominal: Evaluation,
    batch: Evaluation | None,
    *,
    gains_unit: np.ndarray | None = None,
    gain_names: tuple[str, ...] = (),
    chattering_fraction: float = 0.5,
    slow_fraction: float = 0.1,
    mismatch_ratio: float = 1.5,
    finalist_checks: tuple = (),
) -> Diagnosis:
    """Diagnose a tuned controller from its nominal and batch evaluations; the verdict
    has ``finalist_checks`` pending until :meth:`Diagnosis.with_checks` adds them."""
    worst = batch if batch is not None else nominal
    sm, sw = nominal.summary(), worst.summary()
    specs = {}
    for name, chk in worst.spec.items():
        if name == "stable" or name not in nominal.spec:
            continue
        nom = nominal.spec[name]["value"]
        lim = chk["limit"]
        if chk.get("kind") == "min":
            margin = (min(nom, chk["value"]) - lim) / abs(lim)
        else:
            margin = (lim - max(nom, chk["value"])) / abs(lim)
        specs[name] = {
            "nominal": nom,
            "worst": chk["value"],
            "limit": lim,
            "kind": chk.get("kind", "max"),
            "passed": chk["passed"] and nominal.spec[name]["passed"],
            "margin": margin if np.isfinite(margin) else -1.0,
            "text": chk.get("text", name),
            "unit": chk.get("unit", ""),
        }
    facts = []
    if sm["diverged"] or sw["diverged"]:
        facts.append(
            Fact(
                Finding.UNSTABLE,
                "the closed loop diverged"
                + (" on some batch members" if not sm["diverged"] else ""),
                1.0,
            )
        )

    def limit_of(key, default=None):
        s = specs.get(key)
        return s["limit"] if s else default

    ess = max(sm["steady_state_error"], sw["steady_state_error"])
    if ess > 0.5 * limit_of("steady_state_error", 0.02):
        facts.append(
            Fact(
                Finding.STEADY_STATE_ERROR,
                f"steady-state error up to {ess:.2%} of the reference "
                f"(nominal {sm['steady_state_error']:.2%}): no integral action "
                "or load compensation holds the output",
                ess,
            )
        )
    os_limit = limit_of("overshoot", 0.05)
    for key, finding, what in (
        ("overshoot", Finding.OVERSHOOT, "overshoot at start-up / reference steps"),
        ("undershoot", Finding.UNDERSHOOT, "dip below the target after reaching it"),
        ("peak_deviation", Finding.DISTURBANCE_PEAK, "peak deviation after a disturbance"),
    ):
        v = max(sm[key], sw[key])
        lim = limit_of(key, os_limit)
        if v > 0.8 * lim:
            facts.append(Fact(finding, f"{what} up to {v:.2%} (limit {lim:.3g})", v))
    chat = max(float(np.max(e.metrics.duty_variation)) / e.n_periods for e in (nominal, worst))
    scale = float(np.asarray(worst.objective.weights.chattering_scale))
    effort = specs.get("effort_activity")
    if chat > chattering_fraction * scale or (effort and not effort["passed"]):
        facts.append(
            Fact(
                Finding.CHATTERING,
                f"the input moves {chat:.4g} per period on average "
                f"({max(sm['effort_activity'], sw['effort_activity']):.4g} per second): "
                "switching-frequency chattering of a discontinuous law",
                chat,
            )
        )
    for key, finding, what in (
        ("settling_time", Finding.SLOW_SETTLING, "settling after start-up / reference steps"),
        ("recovery_time", Finding.SLOW_RECOVERY, "recovery after a disturbance"),
    ):
        t = max(sm[key], sw[key])
        mine = [s for k, s in specs.items() if k.split("[")[0] == key]
        if mine:
            slow = any(not s["passed"] for s in mine)
        else:
            slow = t > slow_fraction * min(nominal.segment_durations)
        unsettled = not (sm["settled"] and sw["settled"])
        if slow or (unsettled and key == "settling_time"):
            facts.append(
                Fact(
                    finding,
                    f"{what} takes {format_value(t, 's')} to the "
                    f"{nominal.metrics.bands[0].describe()} band"
                    + (" (some segment never settles)" if unsettled else ""),
                    t,
                )
            )
    sat = max(sm["saturation_time"], sw["saturation_time"]) / sum(nominal.segment_durations)
    if sat > 0.02:
        facts.append(Fact(Finding.SATURATED, f"the input is saturated {sat:.1%} of the time", sat))
    pk = specs.get("peak_current")
    if pk and not pk["passed"]:
        facts.append(
            Fact(
                Finding.PEAK_CURRENT,
                f"peak current {pk['worst']:.3g} A above the limit {pk['limit']:g} A",
                pk["worst"],
            )
        )
    if batch is not None:
        ratio = batch.cost / max(nominal.cost, 1e-12)
        if ratio > mismatch_ratio or (nominal.passed and not batch.passed):
            facts.append(
                Fact(
                    Finding.MISMATCH_SENSITIVE,
                    f"J rises from {nominal.cost:.3g} on the nominal case to "
                    f"{batch.cost:.3g} over the uncertainty batch "
                    f"({ratio:.2f} times the nominal J)",
                    ratio,
                )
            )
    linear_facts = {
        "phase_margin": (Finding.LOW_PHASE_MARGIN, "phase margin {v:.1f} deg (limit {lim:g} deg)"),
        "gain_margin": (Finding.LOW_GAIN_MARGIN, "gain margin {v:.1f} dB (limit {lim:g} dB)"),
        "sensitivity_peak": (
            Finding.HIGH_SENSITIVITY,
            "sensitivity peak Ms = {v:.2f} (limit {lim:g})",
        ),
        "max_pole_real": (
            Finding.SLOW_POLES,
            "slowest closed-loop pole at Re s = {v:.3g} 1/s (limit {lim:g})",
        ),
    }
    for name, (finding, text) in linear_facts.items():
        if name in specs and not specs[name]["passed"]:
            s = specs[name]
            v = (
                min(s["nominal"], s["worst"])
                if s["kind"] == "min"
                else max(s["nominal"], s["worst"])
            )
            facts.append(Fact(finding, text.format(v=v, lim=s["limit"]), float(v)))
    stable_lin = worst.spec.get("stable", {})
    if stable_lin.get("passed") is False and not (sm["diverged"] or sw["diverged"]):
        facts.append(
            Fact(
                Finding.LINEAR_UNSTABLE,
                "the linearised closed loop has a pole outside the unit circle "
                "(it may diverge after the simulated time)",
                1.0,
            )
        )
    if gains_unit is not None:
        at = [n for n, z in zip(gain_names, np.atleast_1d(gains_unit)) if z < 0.01 or z > 0.99]
        if at:
            facts.append(
                Fact(
                    Finding.GAIN_AT_BOUND,
                    "tuned gains at a search bound: " + ", ".join(at),
                    float(len(at)),
                )
            )
    terms = tuple(worst.term_table())
    if worst.cost > 0:
        top = max(terms, key=lambda r: r["contribution"], default=None)
        if top is not None and top["share"] > 0.5 and top["term"] not in ("divergence",):
            facts.append(
                Fact(
                    Finding.DOMINANT_TERM,
                    f"{top['term']} is {100 * top['share']:.0f} % of J "
                    f"({top['contribution']:.3g} of {worst.cost:.3g})",
                    top["share"],
                )
            )
    verdict = averaged_verdict(nominal, batch, finalist_checks=finalist_checks)
    features = waveform_features(nominal, 0, "nominal")
    if batch is not None and batch.member_costs.size > 1:
        i = int(np.argmax(batch.member_costs))
        if i != 0:
            features += waveform_features(batch, i, f"batch member #{i} (highest J)")
    return Diagnosis(
        passed=verdict.passed,
        nominal_passed=bool(nominal.passed),
        cost=float(worst.cost),
        specs=specs,
        facts=tuple(facts),
        terms=terms,
        verdict=verdict,
        features=tuple(features),
    )


def waveform_features(ev: Evaluation, member: int, label: str) -> list[str]:
    """Compact figures of one member's waveform, segment by segment (what a designer
    reads off the plot): the excursions and settling of each start-up, reference step
    and disturbance, then the run's input activity, saturation and peak current."""
    from ..metrics import SegmentKind

    m = ev.metrics

    def at(name):
        return np.asarray(getattr(m, name))[member]

    over, under, dev = at("overshoot"), at("undershoot"), at("peak_deviation")
    ess, settle, settled, rise = (
        at("steady_state_error"),
        at("settling_time"),
        at("settled"),
        at("rise_time"),
    )
    band = m.bands[0].describe() if m.bands else "band"
    starts = np.concatenate([[0.0], np.cumsum(m.durations)[:-1]])
    out = []
    for j, kind in enumerate(m.segment_kinds):
        t_set = f"{1e3 * float(settle[j, 0]):.3g} ms" if bool(settled[j, 0]) else "never"
        if kind is SegmentKind.DISTURBANCE:
            back = (
                f"stays within {band}"
                if bool(settled[j, 0]) and float(settle[j, 0]) == 0.0
                else f"recovery to {band} {t_set}"
            )
            body = f"peak deviation {100 * float(dev[j]):.3g} %, {back}"
        else:
            body = (
                f"overshoot {100 * float(over[j]):.3g} %, undershoot {100 * float(under[j]):.3g} "
                f"%, rise {1e3 * float(rise[j]):.3g} ms, settling to {band} {t_set}"
            )
        out.append(
            f"- {label}, {kind.value} at t = {float(starts[j]):.4g} s: {body}, "
            f"steady-state error {100 * float(ess[j]):.3g} %"
        )
    activity = float(np.asarray(m.duty_variation)[member]) / max(m.t_end, 1e-30)
    sat = float(np.asarray(m.saturation_time)[member])
    out.append(
        f"- {label}, whole run: input activity {activity:.4g} per s (total variation), "
        f"at an input limit {1e3 * sat:.3g} ms ({100 * sat / max(m.t_end, 1e-30):.2g} % of "
        f"the run), peak of the plant's current {float(np.asarray(m.peak_current)[member]):.4g}"
        + ("; DIVERGED" if bool(np.asarray(m.diverged)[member]) else "")
    )
    return out
