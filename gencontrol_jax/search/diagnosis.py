"""Feedback interpretation: from metrics and spec to a structured diagnosis.

The diagnosis is what the upper level reasons on. It lists every spec limit with
its value and margin (nominal and worst case over the uncertainty batch) and a set
of named **facts**, each with the numbers that triggered it:

- ``unstable``: a run diverged (nominal or any batch member);
- ``steady_state_error``: worst steady-state error above half its limit;
- ``overshoot`` / ``undershoot``: worst excursion above 80 % of the overshoot limit;
- ``chattering``: mean |duty change| per period above ``chattering_threshold``;
- ``slow_settling``: 2 % settling slower than ``slow_fraction`` of a segment, or unsettled;
- ``saturated``: the input was saturated for more than 2 % of the time;
- ``mismatch_sensitive``: the batch worst J is more than ``mismatch_ratio`` times the
  nominal J, or the batch fails a spec the nominal case meets;
- ``gain_at_bound``: a tuned gain sits within 1 % of its search bound;
- ``low_phase_margin`` / ``low_gain_margin`` / ``high_sensitivity`` / ``slow_poles``:
  a frequency-domain limit of the spec fails (from the loop's linear analysis);
- ``linear_unstable``: the linearised closed loop has a pole outside the unit circle.
"""

from dataclasses import asdict, dataclass, field

import numpy as np

from ..tuning import Evaluation


@dataclass(frozen=True)
class Fact:
    name: str
    detail: str
    value: float


@dataclass(frozen=True)
class Diagnosis:
    passed: bool
    nominal_passed: bool
    cost: float
    specs: dict
    facts: tuple[Fact, ...] = field(default_factory=tuple)

    def has(self, name: str) -> bool:
        return any(f.name == name for f in self.facts)

    def fact(self, name: str) -> Fact | None:
        return next((f for f in self.facts if f.name == name), None)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Diagnosis":
        return cls(
            passed=d["passed"],
            nominal_passed=d["nominal_passed"],
            cost=d["cost"],
            specs=d["specs"],
            facts=tuple(Fact(**f) for f in d["facts"]),
        )

    def to_text(self) -> str:
        lines = [
            f"J = {self.cost:.4g}; spec {'MET' if self.passed else 'NOT met'} "
            f"(nominal {'met' if self.nominal_passed else 'not met'})."
        ]
        for name, s in self.specs.items():
            lines.append(
                f"- {name}: nominal {s['nominal']:.4g}, worst over batch {s['worst']:.4g}, "
                f"limit {s['limit']:.4g} -> {'pass' if s['passed'] else 'FAIL'}"
                f" (margin {s['margin']:+.1%})"
            )
        if self.facts:
            lines.append("Findings:")
            lines += [f"- {f.name}: {f.detail}" for f in self.facts]
        else:
            lines.append("Findings: none beyond the numbers above.")
        return "\n".join(lines)


def diagnose(
    nominal: Evaluation,
    batch: Evaluation | None,
    *,
    gains_unit: np.ndarray | None = None,
    gain_names: tuple[str, ...] = (),
    chattering_threshold: float = 0.005,
    slow_fraction: float = 0.1,
    mismatch_ratio: float = 1.5,
) -> Diagnosis:
    worst = batch if batch is not None else nominal
    sm, sw = nominal.metrics.summary(), worst.metrics.summary()
    specs = {}
    for name, chk in worst.spec.items():
        if name == "stable":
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
            "margin": margin,
        }
    facts = []
    if sm["diverged"] or sw["diverged"]:
        facts.append(
            Fact(
                "unstable",
                "the closed loop diverged"
                + (" on some batch members" if not sm["diverged"] else ""),
                1.0,
            )
        )
    limits = {n: s["limit"] for n, s in specs.items()}
    ess = max(sm["steady_state_error"], sw["steady_state_error"])
    if ess > 0.5 * limits.get("steady_state_error", 0.02):
        facts.append(
            Fact(
                "steady_state_error",
                f"steady-state error up to {ess:.2%} of the reference "
                f"(nominal {sm['steady_state_error']:.2%}): no integral action "
                "or load compensation holds the output",
                ess,
            )
        )
    os_limit = limits.get("overshoot", 0.05)
    for key in ("overshoot", "undershoot"):
        v = max(sm[key], sw[key])
        if v > 0.8 * os_limit:
            facts.append(Fact(key, f"{key} up to {v:.2%} (limit {os_limit:.0%})", v))
    chat = max(float(np.max(e.metrics.duty_variation)) / e.n_periods for e in (nominal, worst))
    if chat > chattering_threshold:
        facts.append(
            Fact(
                "chattering",
                f"the duty moves {chat:.4f} per period on average "
                "(switching-frequency chattering of a discontinuous law)",
                chat,
            )
        )
    seg = min(nominal.segment_durations)
    ts = max(sm["settling_time"], sw["settling_time"])
    ts_limit = limits.get("settling_time")
    slow = ts > ts_limit if ts_limit is not None else ts > slow_fraction * seg
    if not (sm["settled"] and sw["settled"]) or slow:
        facts.append(
            Fact(
                "slow_settling",
                f"2 % settling takes {1e3 * ts:.1f} ms"
                + ("" if sm["settled"] and sw["settled"] else " (some segment never settles)"),
                ts,
            )
        )
    sat = max(sm["saturation_time"], sw["saturation_time"]) / sum(nominal.segment_durations)
    if sat > 0.02:
        facts.append(Fact("saturated", f"the input is saturated {sat:.1%} of the time", sat))
    if batch is not None:
        ratio = batch.cost / max(nominal.cost, 1e-12)
        if ratio > mismatch_ratio or (nominal.passed and not batch.passed):
            facts.append(
                Fact(
                    "mismatch_sensitive",
                    f"J rises from {nominal.cost:.3g} (nominal) to {batch.cost:.3g} "
                    f"over the uncertainty batch (x{ratio:.2f})",
                    ratio,
                )
            )
    linear_facts = {
        "phase_margin": ("low_phase_margin", "phase margin {v:.1f} deg (limit {lim:g} deg)"),
        "gain_margin": ("low_gain_margin", "gain margin {v:.1f} dB (limit {lim:g} dB)"),
        "sensitivity_peak": ("high_sensitivity", "sensitivity peak Ms = {v:.2f} (limit {lim:g})"),
        "max_pole_real": (
            "slow_poles",
            "slowest closed-loop pole at Re s = {v:.3g} 1/s (limit {lim:g})",
        ),
    }
    for name, (fact, text) in linear_facts.items():
        if name in specs and not specs[name]["passed"]:
            s = specs[name]
            v = (
                min(s["nominal"], s["worst"])
                if s["kind"] == "min"
                else max(s["nominal"], s["worst"])
            )
            facts.append(Fact(fact, text.format(v=v, lim=s["limit"]), float(v)))
    stable_lin = worst.spec.get("stable", {})
    if stable_lin.get("passed") is False and not (sm["diverged"] or sw["diverged"]):
        facts.append(
            Fact(
                "linear_unstable",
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
                    "gain_at_bound",
                    "tuned gains at a search bound: " + ", ".join(at),
                    float(len(at)),
                )
            )
    return Diagnosis(
        passed=bool(nominal.passed and worst.passed),
        nominal_passed=bool(nominal.passed),
        cost=float(worst.cost),
        specs=specs,
        facts=tuple(facts),
    )
