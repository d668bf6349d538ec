"""Closed-loop performance metrics, accumulated online or computed from a trajectory.

Definitions (``y_k`` the output sampled at the start of control period ``k``,
``r_k`` the reference, ``e_k = (y_k - r_k) / |r_k|`` the *relative* error, ``dt`` the
control period). The run is cut into **segments** at every period where a schedule
changes (start-up at t = 0, then each load / input / reference step); ``tau_k`` is the
time since the start of the segment holding ``k``.

- ``overshoot[s]``: ``max(0, max_k dir_s * e_k)`` over segment ``s``. In a segment
  that starts with a reference change (start-up included) ``dir_s`` is the direction of
  travel, ``sign(r - y)`` at its first sample, so overshoot is the excursion beyond the
  target; in a disturbance segment ``dir_s = +1`` (excursion above the reference).
- ``undershoot[s]``: ``max(0, max_k -dir_s * e_k)``; in a reference-change segment only
  counted once ``|e|`` has entered the first settling band (so the rise itself is not an
  undershoot); in a disturbance segment it is the dip below the reference.
- ``steady_state_error[s]``: ``|mean(e_k)|`` over the last ``steady_window`` fraction
  of the segment (averaging out switching ripple), relative to ``|r|``.
- ``settling_time[s, b]``: time from the segment start to the *last exit* from the band
  ``|e| <= settling_bands[b]`` (0 if it never leaves it); ``settled[s, b]`` is False if
  the last sample of the segment is outside the band (then settling time = segment length).
- ``rise_time[s]``: in a reference-change segment, the time from the first sample at
  which the output has covered ``rise_limits[0]`` (10 %) of the way from its value at
  the segment start to the reference, to the first sample at ``rise_limits[1]`` (90 %),
  as in python-control's ``step_info`` (no interpolation); the segment length if it
  never gets there; 0 in a disturbance segment.
- ``itae``: ``sum_k tau_k |e_k| dt`` over all segments (s^2, relative error).
- ``duty_variation``: total variation of the applied input, ``sum_k |u_k - u_{k-1}|``
  (chattering; per period it is ``duty_variation / n_periods``).
- ``saturation_time``: time (s) the commanded input was outside the actuator limits.
- ``peak_current``: ``max_k |plant.current(x_k)|`` (A for converters).
- ``diverged``: the output became non-finite or ``|e| > divergence``; the plant state is
  frozen from then on so every metric stays finite.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


class MetricsConfig(eqx.Module):
    """Static settings of the metric definitions above."""

    settling_bands: tuple[float, ...] = eqx.field(static=True, default=(0.02,))
    steady_window: float = eqx.field(static=True, default=0.1)
    divergence: float = eqx.field(static=True, default=10.0)
    rise_limits: tuple[float, float] = eqx.field(static=True, default=(0.1, 0.9))

    def __check_init__(self):
        if not self.settling_bands or any(not 0 < b < 1 for b in self.settling_bands):
            raise ValueError(
                "MetricsConfig: settling_bands must be fractions in (0, 1), "
                f"got {self.settling_bands}"
            )
        if not 0 < self.steady_window <= 1:
            raise ValueError(
                f"MetricsConfig: steady_window must be in (0, 1], got {self.steady_window}"
            )
        lo, hi = self.rise_limits
        if not 0 < lo < hi < 1:
            raise ValueError(
                "MetricsConfig: rise_limits must satisfy 0 < low < high < 1, "
                f"got {self.rise_limits}"
            )


class Metrics(eqx.Module):
    """Metrics of one closed-loop run (see the module docstring for definitions)."""

    overshoot: jax.Array
    undershoot: jax.Array
    steady_state_error: jax.Array
    settling_time: jax.Array
    settled: jax.Array
    rise_time: jax.Array
    itae: jax.Array
    duty_variation: jax.Array
    saturation_time: jax.Array
    peak_current: jax.Array
    diverged: jax.Array

    def summary(self) -> dict[str, float]:
        """Worst-case scalars (host floats): what a spec is checked against."""
        return {
            "overshoot": float(np.max(self.overshoot)),
            "undershoot": float(np.max(self.undershoot)),
            "steady_state_error": float(np.max(self.steady_state_error)),
            "settling_time": float(np.max(self.settling_time[..., 0])),
            "settled": bool(np.all(self.settled)),
            "rise_time": float(np.max(self.rise_time)),
            "itae": float(np.max(self.itae)),
            "duty_variation": float(np.max(self.duty_variation)),
            "saturation_time": float(np.max(self.saturation_time)),
            "peak_current": float(np.max(self.peak_current)),
            "diverged": bool(np.any(self.diverged)),
        }


class SegmentTable(eqx.Module):
    """Per-period segment bookkeeping derived (in numpy) from a scenario's timing."""

    k: np.ndarray
    seg: np.ndarray
    tau: np.ndarray
    first: np.ndarray
    in_window: np.ndarray
    n_window: np.ndarray
    durations: np.ndarray
    reference_steps: np.ndarray

    @classmethod
    def from_scenario(cls, scenario, config: MetricsConfig) -> "SegmentTable":
        n, dt = scenario.n_periods, scenario.control_period
        starts = np.array(scenario.segment_starts)
        ends = np.append(starts[1:], n)
        k = np.arange(n)
        seg = np.searchsorted(starts, k, side="right") - 1
        tau = (k - starts[seg]) * dt
        lengths = ends - starts
        win = np.maximum(1, np.round(config.steady_window * lengths).astype(int))
        in_window = k >= (ends[seg] - win[seg])
        return cls(
            k=k,
            seg=seg,
            tau=tau,
            first=k == starts[seg],
            in_window=in_window,
            n_window=win,
            durations=lengths * dt,
            reference_steps=np.array(scenario.reference_steps),
        )


class SegmentAccumulator(eqx.Module):
    """Online metrics of one segment, carried through that segment's scan."""

    overshoot: jax.Array
    undershoot: jax.Array
    reached: jax.Array
    direction: jax.Array
    last_out: tuple
    window_sum: jax.Array
    y_start: jax.Array
    travel: jax.Array
    t_low: jax.Array
    t_high: jax.Array

    @classmethod
    def init(cls, reference_step: bool, y0, r0, config: MetricsConfig) -> "SegmentAccumulator":
        """``y0``, ``r0``: output and reference at the segment's first sample."""
        f = jnp.result_type(float)
        z = jnp.zeros((), f)
        direction = jnp.where(y0 > r0, -1.0, 1.0) if reference_step else jnp.ones((), f)
        return cls(
            overshoot=z,
            undershoot=z,
            reached=jnp.asarray(not reference_step),
            direction=jnp.asarray(direction, f),
            last_out=tuple(z for _ in config.settling_bands),
            window_sum=z,
            y_start=jnp.asarray(y0, f),
            travel=jnp.asarray(r0 - y0, f) if reference_step else jnp.zeros((), f),
            t_low=jnp.full((), jnp.inf, f),
            t_high=jnp.full((), jnp.inf, f),
        )

    def update(self, rel, absrel, tau, in_window, dt, config: MetricsConfig, y):
        signed = self.direction * rel
        reached = self.reached | (absrel <= config.settling_bands[0])
        # fraction of the way from the segment's start to the reference
        progress = (y - self.y_start) / jnp.where(self.travel == 0, 1.0, self.travel)
        lo, hi = config.rise_limits
        return SegmentAccumulator(
            overshoot=jnp.maximum(self.overshoot, signed),
            undershoot=jnp.where(reached, jnp.maximum(self.undershoot, -signed), self.undershoot),
            reached=reached,
            direction=self.direction,
            last_out=tuple(
                jnp.where(absrel > band, tau + dt, last)
                for band, last in zip(config.settling_bands, self.last_out)
            ),
            window_sum=self.window_sum + jnp.where(in_window, rel, 0.0),
            y_start=self.y_start,
            travel=self.travel,
            t_low=jnp.where(jnp.isinf(self.t_low) & (progress >= lo), tau, self.t_low),
            t_high=jnp.where(jnp.isinf(self.t_high) & (progress >= hi), tau, self.t_high),
        )

    def rise_time(self, duration):
        """10-90 % rise time (segment length if not risen; 0 without a reference step)."""
        rise = jnp.where(jnp.isinf(self.t_high), duration, self.t_high - self.t_low)
        return jnp.where(self.travel == 0, 0.0, rise)


class RunAccumulator(eqx.Module):
    """Online metrics over the whole run."""

    itae: jax.Array
    duty_variation: jax.Array
    saturated: jax.Array
    peak_current: jax.Array
    diverged: jax.Array
    u_prev: jax.Array

    @classmethod
    def init(cls) -> "RunAccumulator":
        f = jnp.result_type(float)
        z = jnp.zeros((), f)
        return cls(
            itae=z,
            duty_variation=z,
            saturated=jnp.zeros((), jnp.int32),
            peak_current=z,
            diverged=jnp.zeros((), bool),
            u_prev=z,
        )

    def update(self, k, absrel, finite, tau, u, u_cmd, current, bounds, dt, config):
        lo, hi = bounds
        return RunAccumulator(
            itae=self.itae + tau * absrel * dt,
            duty_variation=self.duty_variation + jnp.where(k > 0, jnp.abs(u - self.u_prev), 0.0),
            saturated=self.saturated + ((u_cmd < lo) | (u_cmd > hi)).astype(jnp.int32),
            peak_current=jnp.maximum(self.peak_current, jnp.abs(current)),
            diverged=self.diverged | ~finite | (absrel > config.divergence),
            u_prev=u,
        )


def relative_error(y, r, config: MetricsConfig):
    """``(rel, |rel|, finite)`` with non-finite errors replaced by a diverged value."""
    rel = (y - r) / jnp.abs(r)
    finite = jnp.isfinite(rel)
    rel = jnp.where(finite, rel, config.divergence * 2.0)
    return rel, jnp.abs(rel), finite


def finalize(segments: list, run: RunAccumulator, table: SegmentTable, dt: float) -> Metrics:
    durations = jnp.asarray(table.durations)[:, None]
    last_out = jnp.stack([jnp.stack(s.last_out) for s in segments])
    window = jnp.stack([s.window_sum for s in segments])
    return Metrics(
        overshoot=jnp.stack([s.overshoot for s in segments]),
        undershoot=jnp.stack([s.undershoot for s in segments]),
        steady_state_error=jnp.abs(window / jnp.asarray(table.n_window)),
        settling_time=last_out,
        settled=last_out < durations - 0.5 * dt,
        rise_time=jnp.stack([s.rise_time(d) for s, d in zip(segments, table.durations)]),
        itae=run.itae,
        duty_variation=run.duty_variation,
        saturation_time=run.saturated * dt,
        peak_current=run.peak_current,
        diverged=run.diverged,
    )


def metrics_from_trajectory(trajectory: dict, scenario, config: MetricsConfig = MetricsConfig()):
    """The same :class:`Metrics`, computed in numpy from a recorded trajectory.

    An independent implementation of the definitions (segment by segment, array
    formulas), used to cross-check the online accumulation and for reports.
    """
    table = SegmentTable.from_scenario(scenario, config)
    dt = scenario.control_period
    y = np.asarray(trajectory["output"], dtype=float)
    r = np.asarray(trajectory["reference"], dtype=float)
    u = np.asarray(trajectory["input"], dtype=float)
    u_cmd = np.asarray(trajectory["command"], dtype=float)
    cur = np.asarray(trajectory["current"], dtype=float)
    lo, hi = trajectory["input_bounds"]
    with np.errstate(invalid="ignore", divide="ignore"):
        e = (y - r) / np.abs(r)
    finite = np.isfinite(e)
    e = np.where(finite, e, 2 * config.divergence)
    bands = np.asarray(config.settling_bands)
    n_seg = len(table.durations)
    os_, us_, ess = np.zeros(n_seg), np.zeros(n_seg), np.zeros(n_seg)
    ts = np.zeros((n_seg, len(bands)))
    rise = np.zeros(n_seg)
    rise_lo, rise_hi = config.rise_limits
    for s in range(n_seg):
        idx = np.flatnonzero(table.seg == s)
        es = e[idx]
        d = (-1.0 if es[0] > 0 else 1.0) if table.reference_steps[s] else 1.0
        os_[s] = max(0.0, np.max(d * es))
        if table.reference_steps[s]:
            inside = np.flatnonzero(np.abs(es) <= bands[0])
            tail = es[inside[0] :] if inside.size else es[:0]
        else:
            tail = es
        us_[s] = max(0.0, np.max(-d * tail)) if tail.size else 0.0
        ess[s] = abs(np.mean(es[table.in_window[idx]]))
        travel = r[idx[0]] - y[idx[0]]
        if table.reference_steps[s] and travel != 0:
            prog = (y[idx] - y[idx[0]]) / travel
            i_lo, i_hi = np.flatnonzero(prog >= rise_lo), np.flatnonzero(prog >= rise_hi)
            rise[s] = (i_hi[0] - i_lo[0]) * dt if i_hi.size else table.durations[s]
        for b, band in enumerate(bands):
            out = np.flatnonzero(np.abs(es) > band)
            ts[s, b] = (out[-1] + 1) * dt if out.size else 0.0
    du = np.abs(np.diff(u))
    return Metrics(
        overshoot=os_,
        undershoot=us_,
        steady_state_error=ess,
        settling_time=ts,
        settled=ts < table.durations[:, None] - 0.5 * dt,
        rise_time=rise,
        itae=float(np.sum(table.tau * np.abs(e) * dt)),
        duty_variation=float(np.sum(du)),
        saturation_time=float(np.sum((u_cmd < lo) | (u_cmd > hi)) * dt),
        peak_current=float(np.max(np.abs(cur))),
        diverged=bool(np.any(~finite) or np.any(np.abs(e) > config.divergence)),
    )


def step_response_metrics(
    y,
    dt: float,
    *,
    final=None,
    settling_band: float = 0.02,
    rise_limits: tuple[float, float] = (0.1, 0.9),
) -> dict:
    """Step-response figures of a sampled response ``y[k] = y(k dt)`` (JAX, jittable).

    ``final`` is the value the response should settle to (default: the last sample).
    The definitions are python-control's ``step_info`` for a response starting at 0:
    rise time from the first sample at ``rise_limits[0] * final`` to the first at
    ``rise_limits[1] * final``; settling time is the time of the sample after the last
    one with ``|y / final - 1| >= settling_band``; overshoot and undershoot are
    fractions of ``|final|`` (not percent); ``peak`` and ``peak_time`` of ``|y|``.
    """
    y = jnp.asarray(y)
    final = y[-1] if final is None else jnp.asarray(final, y.dtype)
    t = jnp.arange(y.shape[-1]) * dt
    sgn = jnp.sign(final)
    n = y.shape[-1]

    def first(mask):
        return jnp.where(jnp.any(mask), jnp.argmax(mask), n - 1)

    i_lo = first(sgn * (y - rise_limits[0] * final) >= 0)
    i_hi = first(sgn * (y - rise_limits[1] * final) >= 0)
    outside = jnp.abs(y / final - 1.0) >= settling_band
    last_out = jnp.where(jnp.any(outside), n - 1 - jnp.argmax(outside[::-1]), -1)
    settle_idx = jnp.minimum(last_out + 1, n - 1)
    i_peak = jnp.argmax(jnp.abs(y))
    return {
        "rise_time": t[i_hi] - t[i_lo],
        "settling_time": t[settle_idx],
        "overshoot": jnp.maximum(0.0, jnp.max(sgn * y) / jnp.abs(final) - 1.0),
        "undershoot": jnp.maximum(0.0, -jnp.min(sgn * y) / jnp.abs(final)),
        "peak": jnp.abs(y[i_peak]),
        "peak_time": t[i_peak],
        "steady_state_error": jnp.abs(y[-1] - final) / jnp.abs(final),
    }
