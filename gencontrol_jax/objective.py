"""Specification, weights and the scalar objective J.

``J = sum_i w_i M_i + penalty * sum_j violation_j + divergence``, each
term dimensionless (``violation_j = max(0, M_j / spec_j - 1)`` for an upper limit,
``max(0, 1 - M_j / spec_j)`` for a lower one, capped at 100; see :class:`Weights` for
the normalisations), evaluated per scenario and aggregated over a batch by the mean
or the worst case.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .metrics import Metrics

# limit kinds: an upper limit is met when value < limit, a lower one when value > limit
UPPER_LIMITS = (
    "overshoot",
    "steady_state_error",
    "undershoot",
    "settling_time",
    "peak_current",
    "rise_time",
    "sensitivity_peak",
    "max_pole_real",
)
LOWER_LIMITS = ("settling_time_min", "phase_margin", "gain_margin")
LINEAR_LIMITS = ("phase_margin", "gain_margin", "sensitivity_peak", "max_pole_real")
UNITS = {
    "settling_time": "s",
    "settling_time_min": "s",
    "rise_time": "s",
    "peak_current": "A",
    "phase_margin": "deg",
    "gain_margin": "dB",
    "max_pole_real": "1/s",
}


class Spec(eqx.Module):
    """Design specification (fractions of |reference|, seconds, amperes).

    Defaults are the paper's: overshoot < 5 %, steady-state error < 2 %. Optional
    limits are ``None`` (not constrained). Every limit is checked on the worst case
    (worst segment, worst batch member); ``overshoot`` covers the start-up overshoot and
    the load-step peaks above the reference, ``undershoot`` (when set) the dips below it.

    Upper limits (met when the value is below): ``overshoot``, ``steady_state_error``,
    ``undershoot`` (fractions of the reference), ``settling_time`` and ``rise_time``
    (s, 2 % band and 10-90 %), ``peak_current`` (A), ``sensitivity_peak`` (Ms) and
    ``max_pole_real`` (1/s: every closed-loop pole's continuous-equivalent real part
    below it, e.g. ``-0.01``). Lower limits (met when above): ``settling_time_min``
    (s, the first segment's settling time: not faster than this), ``phase_margin``
    (deg) and ``gain_margin`` (dB). The last four come from the linear analysis of the
    loop (:mod:`gencontrol_jax.analysis`), computed for every particle when set.
    """

    overshoot: float = eqx.field(static=True, default=0.05)
    steady_state_error: float = eqx.field(static=True, default=0.02)
    undershoot: float | None = eqx.field(static=True, default=None)
    settling_time: float | None = eqx.field(static=True, default=None)
    peak_current: float | None = eqx.field(static=True, default=None)
    rise_time: float | None = eqx.field(static=True, default=None)
    settling_time_min: float | None = eqx.field(static=True, default=None)
    phase_margin: float | None = eqx.field(static=True, default=None)
    gain_margin: float | None = eqx.field(static=True, default=None)
    sensitivity_peak: float | None = eqx.field(static=True, default=None)
    max_pole_real: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        for name in (*UPPER_LIMITS, *LOWER_LIMITS):
            v = getattr(self, name)
            if v is None:
                continue
            if name == "max_pole_real":
                if not np.isfinite(v):
                    raise ValueError(f"Spec: max_pole_real must be finite, got {v}")
            elif not (np.isfinite(v) and v > 0):
                raise ValueError(f"Spec: {name} must be > 0, got {v}")
        if self.sensitivity_peak is not None and self.sensitivity_peak <= 1:
            raise ValueError(
                f"Spec: sensitivity_peak must be > 1 (Ms >= 1 always), got {self.sensitivity_peak}"
            )
        if (
            self.settling_time is not None
            and self.settling_time_min is not None
            and self.settling_time_min >= self.settling_time
        ):
            raise ValueError(
                f"Spec: settling_time_min ({self.settling_time_min:g} s) must be below "
                f"settling_time ({self.settling_time:g} s)"
            )

    def limits(self) -> dict[str, float]:
        """Every set limit, ``{name: value}`` (see :meth:`kind` for its direction)."""
        names = (*UPPER_LIMITS, *LOWER_LIMITS)
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    @staticmethod
    def kind(name: str) -> str:
        """``"max"`` for an upper limit, ``"min"`` for a lower one."""
        return "min" if name in LOWER_LIMITS else "max"

    @property
    def needs_linear(self) -> bool:
        """Does a limit need the loop's linear analysis?"""
        return any(getattr(self, n) is not None for n in LINEAR_LIMITS)

    def describe(self, name: str) -> str:
        """``"phase margin > 45 deg"``-style text of one limit."""
        op = ">" if self.kind(name) == "min" else "<"
        unit = UNITS.get(name, "")
        frac = name in ("overshoot", "steady_state_error", "undershoot")
        value = f"{getattr(self, name):.3g}" + (" of the reference" if frac else f" {unit}")
        return f"{name.replace('_', ' ')} {op} {value}".rstrip()

    def check(self, metrics: Metrics, figures=None) -> dict[str, dict]:
        """Per-limit ``{"value", "limit", "kind", "passed"}`` on the worst case (host floats).

        ``figures``: the loop's linear figures (needed when a linear limit is set).
        """
        values = spec_values(metrics, figures)
        out = {}
        for name, limit in self.limits().items():
            if name not in values:
                raise ValueError(f"Spec: {name} needs the loop's linear figures")
            v = values[name]
            ok = v > limit if self.kind(name) == "min" else v < limit
            out[name] = {"value": v, "limit": limit, "kind": self.kind(name), "passed": bool(ok)}
        diverged = bool(np.any(np.asarray(metrics.diverged)))
        unstable = figures is not None and not values["linear_stable"]
        out["stable"] = {
            "value": float(diverged or unstable),
            "limit": 0.5,
            "kind": "max",
            "passed": not (diverged or unstable),
        }
        return out

    def passed(self, metrics: Metrics, figures=None) -> bool:
        return all(v["passed"] for v in self.check(metrics, figures).values())


def spec_values(metrics: Metrics, figures=None) -> dict[str, float]:
    """Worst-case host values of every spec quantity (over segments and batch members)."""
    summary = metrics.summary()
    ts = np.asarray(metrics.settling_time)[..., 0]
    settled = np.asarray(metrics.settled)[..., 0]
    out = {k: summary[k] for k in ("overshoot", "steady_state_error", "undershoot")}
    out["peak_current"] = summary["peak_current"]
    out["rise_time"] = summary["rise_time"]
    out["settling_time"] = float(np.max(np.where(settled, ts, np.inf)))
    out["settling_time_min"] = float(np.min(ts[..., 0]))
    if figures is not None:
        pm = np.asarray(figures.phase_margin)
        gm = np.asarray(figures.gain_margin)
        out["phase_margin"] = float(np.min(np.where(np.isnan(pm), -np.inf, pm)))
        out["gain_margin"] = float(np.min(np.where(np.isnan(gm), -np.inf, gm)))
        out["sensitivity_peak"] = float(np.max(np.nan_to_num(figures.sensitivity_peak, nan=np.inf)))
        out["max_pole_real"] = float(np.max(np.nan_to_num(figures.max_pole_real, nan=np.inf)))
        out["linear_stable"] = bool(np.all(np.asarray(figures.spectral_radius) < 1.0))
    return out


class Weights(eqx.Module):
    """Weights of the dimensionless terms of J.

    - ``overshoot``, ``undershoot``: times ``M / spec.overshoot`` (worst segment).
    - ``steady_state_error``: times ``M / spec.steady_state_error`` (worst segment).
    - ``settling``: times the mean over segments of ``t_s / (0.05 * segment length)``
      (first band).
    - ``itae``: times ``itae / itae_scale`` (default ``1e-4 s^2``, the paper's scale).
    - ``chattering``: times the mean ``|u_k - u_{k-1}|`` per period, divided by
      ``chattering_scale`` (default 0.01, a duty step of 1 %).
    - ``saturation``: times the fraction of time the input was saturated.
    - ``penalty``: times the summed relative violation of every spec limit.
    - ``divergence``: added when the run diverged.
    """

    overshoot: float = eqx.field(static=True, default=1.0)
    undershoot: float = eqx.field(static=True, default=1.0)
    steady_state_error: float = eqx.field(static=True, default=1.0)
    settling: float = eqx.field(static=True, default=1.0)
    itae: float = eqx.field(static=True, default=1.0)
    chattering: float = eqx.field(static=True, default=1.0)
    saturation: float = eqx.field(static=True, default=0.1)
    penalty: float = eqx.field(static=True, default=10.0)
    divergence: float = eqx.field(static=True, default=1000.0)
    itae_scale: float = eqx.field(static=True, default=1e-4)
    chattering_scale: float = eqx.field(static=True, default=0.01)

    def __check_init__(self):
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"Weights: {name} must be >= 0, got {v}")
        for name in ("itae_scale", "chattering_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"Weights: {name} must be > 0, got {getattr(self, name)}")

    @classmethod
    def for_tracking(cls, scenario, input_scale: float, **overrides) -> "Weights":
        """Scale-free weights for a reference-step problem of any time scale.

        ``itae_scale = (t_end / 20)^2`` (a response that settles in a tenth of the run
        scores about 1) and ``chattering_scale = 0.01 * input_scale`` (``input_scale``
        the steady input, e.g. ``reference / dc_gain``).
        """
        kwargs = dict(
            itae_scale=(scenario.t_end / 20.0) ** 2,
            chattering_scale=0.01 * max(abs(float(input_scale)), 1e-12),
        )
        kwargs.update(overrides)
        return cls(**kwargs)


class Objective(eqx.Module):
    """Spec + weights -> J; ``aggregate`` is ``"mean"`` or ``"worst"`` over a batch."""

    spec: Spec = Spec()
    weights: Weights = Weights()
    aggregate: str = eqx.field(static=True, default="mean")

    def __check_init__(self):
        if self.aggregate not in ("mean", "worst"):
            raise ValueError(
                f"Objective: aggregate must be 'mean' or 'worst', got {self.aggregate!r}"
            )

    def terms(self, m: Metrics, durations, n_periods: int, figures=None) -> dict:
        """The weighted terms of J for one run (jittable); ``figures`` from
        :func:`gencontrol_jax.analysis.loop_figures` when the spec needs them."""
        s, w = self.spec, self.weights
        os_ = jnp.max(m.overshoot)
        us_ = jnp.max(m.undershoot)
        ess = jnp.max(m.steady_state_error)
        durations = jnp.asarray(durations)
        ts = m.settling_time[..., 0] / (0.05 * durations)
        sat_frac = m.saturation_time / jnp.sum(durations)
        values = {
            "overshoot": os_,
            "steady_state_error": ess,
            "undershoot": us_,
            "settling_time": jnp.max(
                jnp.where(m.settled[..., 0], m.settling_time[..., 0], 10.0 * jnp.max(durations))
            ),
            "peak_current": m.peak_current,
            "rise_time": jnp.max(m.rise_time),
            "settling_time_min": m.settling_time[0, 0],
        }
        unstable = 0.0
        if figures is not None:
            values.update(
                phase_margin=figures.phase_margin,
                gain_margin=figures.gain_margin,
                sensitivity_peak=figures.sensitivity_peak,
                max_pole_real=figures.max_pole_real,
            )
            # a linearly unstable loop: margins mean nothing; penalise by how unstable
            unstable = jnp.minimum(
                10.0, 1.0 + 100.0 * jnp.maximum(0.0, figures.spectral_radius - 1.0)
            ) * (figures.spectral_radius >= 1.0)
        violation = unstable
        for n, lim in s.limits().items():
            v = values[n]
            gap = (lim - v) if s.kind(n) == "min" else (v - lim)
            rel = jnp.maximum(0.0, gap / abs(lim))
            violation = violation + jnp.where(jnp.isnan(rel), 100.0, jnp.minimum(rel, 100.0))
        return {
            "overshoot": w.overshoot * os_ / s.overshoot,
            "undershoot": w.undershoot * us_ / s.overshoot,
            "steady_state_error": w.steady_state_error * ess / s.steady_state_error,
            "settling": w.settling * jnp.mean(ts),
            "itae": w.itae * m.itae / w.itae_scale,
            "chattering": w.chattering * m.duty_variation / n_periods / w.chattering_scale,
            "saturation": w.saturation * sat_frac,
            "penalty": w.penalty * violation,
            "divergence": w.divergence * m.diverged.astype(os_.dtype),
        }

    def cost(self, m: Metrics, durations, n_periods: int, figures=None):
        """J for one run, always finite (non-finite -> ``2 * weights.divergence``)."""
        j = sum(self.terms(m, durations, n_periods, figures).values())
        return jnp.where(jnp.isfinite(j), j, 2.0 * self.weights.divergence + 1.0)

    def combine(self, costs):
        """Aggregate per-scenario J over the batch axis (last axis)."""
        return jnp.mean(costs, axis=-1) if self.aggregate == "mean" else jnp.max(costs, axis=-1)
