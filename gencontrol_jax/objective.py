"""Specification, weights and the scalar objective J.

``J = sum_i w_i M_i + penalty * sum_j max(0, M_j / spec_j - 1) + divergence``, each
term dimensionless (see :class:`Weights` for the normalisations), evaluated per
scenario and aggregated over a batch by the mean or the worst case.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .metrics import Metrics


class Spec(eqx.Module):
    """Design specification (fractions of |reference|, seconds, amperes).

    Defaults are the paper's: overshoot < 5 %, steady-state error < 2 %. Optional
    limits are ``None`` (not constrained). Every limit is checked on the worst
    segment; ``overshoot`` covers the start-up overshoot and the load-step peaks above
    the reference, ``undershoot`` (when set) the dips below it.
    """

    overshoot: float = eqx.field(static=True, default=0.05)
    steady_state_error: float = eqx.field(static=True, default=0.02)
    undershoot: float | None = eqx.field(static=True, default=None)
    settling_time: float | None = eqx.field(static=True, default=None)
    peak_current: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        for name in (
            "overshoot",
            "steady_state_error",
            "undershoot",
            "settling_time",
            "peak_current",
        ):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ValueError(f"Spec: {name} must be > 0, got {v}")

    def limits(self) -> dict[str, float]:
        names = ("overshoot", "steady_state_error", "undershoot", "settling_time", "peak_current")
        return {n: getattr(self, n) for n in names if getattr(self, n) is not None}

    def check(self, metrics: Metrics) -> dict[str, dict]:
        """Per-limit ``{"value", "limit", "passed"}`` on the worst case (host floats)."""
        summary = metrics.summary()
        out = {}
        for name, limit in self.limits().items():
            value = summary[name] if name != "settling_time" else _settling(metrics)
            out[name] = {"value": value, "limit": limit, "passed": bool(value < limit)}
        out["stable"] = {
            "value": float(summary["diverged"]),
            "limit": 0.5,
            "passed": not summary["diverged"],
        }
        return out

    def passed(self, metrics: Metrics) -> bool:
        return all(v["passed"] for v in self.check(metrics).values())


def _settling(metrics: Metrics) -> float:
    ts = np.asarray(metrics.settling_time)[..., 0]
    return float(np.max(np.where(np.asarray(metrics.settled)[..., 0], ts, np.inf)))


class Weights(eqx.Module):
    """Weights of the dimensionless terms of J.

    - ``overshoot``, ``undershoot``: times ``M / spec.overshoot`` (worst segment).
    - ``steady_state_error``: times ``M / spec.steady_state_error`` (worst segment).
    - ``settling``: times the mean over segments of ``t_s / (0.05 * segment length)``
      (first band).
    - ``itae``: times ``itae / 1e-4 s^2``.
    - ``chattering``: times the mean ``|u_k - u_{k-1}|`` per period, divided by 0.01.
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

    def __check_init__(self):
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"Weights: {name} must be >= 0, got {v}")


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

    def terms(self, m: Metrics, durations, n_periods: int) -> dict:
        """The weighted terms of J for one run (jittable)."""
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
        }
        violation = sum(jnp.maximum(0.0, values[n] / lim - 1.0) for n, lim in s.limits().items())
        return {
            "overshoot": w.overshoot * os_ / s.overshoot,
            "undershoot": w.undershoot * us_ / s.overshoot,
            "steady_state_error": w.steady_state_error * ess / s.steady_state_error,
            "settling": w.settling * jnp.mean(ts),
            "itae": w.itae * m.itae / 1e-4,
            "chattering": w.chattering * m.duty_variation / n_periods / 0.01,
            "saturation": w.saturation * sat_frac,
            "penalty": w.penalty * violation,
            "divergence": w.divergence * m.diverged.astype(os_.dtype),
        }

    def cost(self, m: Metrics, durations, n_periods: int):
        """J for one run, always finite (non-finite -> ``2 * weights.divergence``)."""
        j = sum(self.terms(m, durations, n_periods).values())
        return jnp.where(jnp.isfinite(j), j, 2.0 * self.weights.divergence + 1.0)

    def combine(self, costs):
        """Aggregate per-scenario J over the batch axis (last axis)."""
        return jnp.mean(costs, axis=-1) if self.aggregate == "mean" else jnp.max(costs, axis=-1)
