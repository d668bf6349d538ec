"""Closed-loop performance metrics, accumulated online or computed from a trajectory.

Definitions (``y_k`` the output sampled at the start of control period ``k``,
``r_k`` the reference, ``e_k = (y_k - r_k) / |r_k|`` the *relative* error, ``dt`` the
control period). The run is cut into **segments** at every period where a schedule
changes; each segment has a :class:`SegmentKind`: the first is the ``startup``, a
segment that starts with a reference change is a ``reference_step``, every other
one (a load, input-voltage or torque step) a ``disturbance``. ``tau_k`` is the time
since the start of the segment holding ``k``. Every metric is computed for every
segment; a spec limit picks the segments it applies to (:mod:`gencontrol_jax.objective`).

- ``overshoot[s]``: ``max(0, max_k dir_s * e_k)``. In a start-up or reference-step
  segment ``dir_s`` is the direction of travel, ``sign(r - y)`` at its first sample,
  so overshoot is the excursion beyond the target; in a disturbance segment
  ``dir_s = +1`` (the excursion above the reference).
- ``undershoot[s]``: in a start-up or reference-step segment, the larger of the
  initial wrong-way motion ``max(0, -dir_s (y_k - y_start) / |r|)`` (a right-half-plane
  zero) and the dip below the target *after the output has reached it*
  (``max(0, -dir_s e_k)`` from the first sample with ``dir_s e_k >= 0`` on). A
  monotone approach that enters the band from one side has no undershoot: the
  samples on the way up are the rise, measured by rise and settling time. In a
  disturbance segment: the dip below the reference, ``max(0, max_k -e_k)``.
- ``peak_deviation[s]``: ``max_k |e_k|`` (the disturbance peak, both directions).
- ``steady_state_error[s]``: ``|mean(e_k)|`` over the last ``steady_window`` fraction
  of the segment (averaging out switching ripple), relative to ``|r|``.
- ``settling_time[s, b]``: time from the segment start to the *last exit* from band
  ``b`` (:class:`Band`: ``|e| <= 2 %`` relative, or ``|y - r| <= 0.5 V`` absolute;
  0 if it never leaves it); ``settled[s, b]`` is False if the last sample of the
  segment is outside the band (then settling time = segment length). After a
  disturbance this is the **recovery time**.
- ``rise_time[s]``: in a start-up or reference-step segment, the time from the first
  sample at which the output has covered ``rise_limits[0]`` (10 %) of the way from its
  value at the segment start to the reference, to the first sample at
  ``rise_limits[1]`` (90 %), as in python-control's ``step_info`` (no interpolation);
  the segment length if it never gets there; 0 in a disturbance segment.
- ``itae``: ``sum_k tau_k |e_k| dt`` over all segments (s^2, relative error).
- ``duty_variation``: total variation of the applied input, ``sum_k |u_k - u_{k-1}|``;
  :attr:`Metrics.effort_activity` is it per second of run (input units / s), a
  chattering measure.
- ``saturation_time``: time (s) the commanded input was outside the actuator limits.
- ``peak_current``: ``max_k |plant.current(x_k)|`` (A for converters).
- ``diverged``: the output became non-finite or ``|e| > divergence``, or the plant
  state became non-finite; the plant state is frozen from then on so every metric
  stays finite.
- ``solver_failures``: control periods in which the integrator reported a failure
  (a diffrax solve that did not finish); always 0 for fixed-step RK4.

The online accumulation runs in **one** ``lax.scan`` over all periods with the
segment index in the scanned inputs (:class:`MetricState`);
:func:`metrics_from_trajectory` is an independent numpy implementation of the same
definitions, segment by segment, used to cross-check it.
"""

import dataclasses
import enum
import math
import re
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


class SegmentKind(enum.StrEnum):
    """What starts a metric segment."""

    STARTUP = "startup"
    REFERENCE_STEP = "reference_step"
    DISTURBANCE = "disturbance"

    @property
    def reference_change(self) -> bool:
        return self is not SegmentKind.DISTURBANCE


REFERENCE_CHANGES = frozenset({SegmentKind.STARTUP, SegmentKind.REFERENCE_STEP})
ALL_SEGMENTS = frozenset(SegmentKind)

_BAND_TEXT = re.compile(r"^\s*([-+0-9.eE]+)\s*(%|[A-Za-z/]+)?\s*$")


@dataclass(frozen=True)
class Band:
    """A tolerance band around the reference for settling and recovery times.

    ``Band(0.02)`` is 2 % of ``|r|``; ``Band(0.5, absolute=True, unit="V")`` is
    ``|y - r| <= 0.5 V``. :meth:`parse` reads ``0.02``, ``"2 %"`` or ``"0.5 V"``.
    """

    value: float
    absolute: bool = False
    unit: str = ""

    def __post_init__(self):
        if not (math.isfinite(self.value) and self.value > 0):
            raise ValueError(f"Band: the width must be > 0, got {self.value}")
        if not self.absolute and self.value >= 1:
            raise ValueError(
                f"Band: a relative band is a fraction of the reference in (0, 1), got "
                f"{self.value:g} (write '{self.value:g} V' for an absolute band)"
            )

    @classmethod
    def parse(cls, spec, output_unit: str = "") -> "Band":
        """``0.02`` or ``"2 %"`` (relative) or ``"0.5 V"`` (absolute, in the output's unit)."""
        if isinstance(spec, Band):
            return spec
        if isinstance(spec, int | float) and not isinstance(spec, bool):
            return cls(float(spec))
        if isinstance(spec, str):
            m = _BAND_TEXT.match(spec)
            if m:
                value, unit = float(m[1]), m[2] or ""
                if unit == "%":
                    return cls(value / 100.0)
                if not unit:
                    return cls(value)
                if output_unit and unit != output_unit:
                    raise ValueError(
                        f"Band: {spec!r} is in {unit}, but the output is in {output_unit}"
                    )
                return cls(value, absolute=True, unit=unit)
        raise ValueError(
            f"Band: expected a fraction (0.02), a percentage ('2 %') or an absolute width "
            f"with its unit ('0.5 V'), got {spec!r}"
        )

    def outside(self, absrel, abserr):
        """Is the sample outside the band? (relative or absolute error given)."""
        return (abserr if self.absolute else absrel) > self.value

    def describe(self) -> str:
        if self.absolute:
            return f"{self.value:g} {self.unit}".rstrip()
        return f"{100 * self.value:g} %"


def _bands(value) -> tuple[Band, ...]:
    return tuple(Band.parse(b) for b in value)


class MetricsConfig(eqx.Module):
    """Static settings of the metric definitions above.

    ``settling_bands``: the bands settling times are computed for (the first is the
    default band of J's settling term and of undershoot's reference); a
    :class:`~gencontrol_jax.tuning.Problem` built from a spec adds every band its
    limits name (:meth:`for_spec`).
    """

    settling_bands: tuple[Band, ...] = eqx.field(
        static=True, default=(Band(0.02),), converter=_bands
    )
    steady_window: float = eqx.field(static=True, default=0.1)
    divergence: float = eqx.field(static=True, default=10.0)
    rise_limits: tuple[float, float] = eqx.field(static=True, default=(0.1, 0.9))

    def __check_init__(self):
        if not self.settling_bands:
            raise ValueError("MetricsConfig: settling_bands must name at least one band")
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

    def band_index(self, band: Band) -> int:
        try:
            return self.settling_bands.index(band)
        except ValueError:
            raise ValueError(
                f"MetricsConfig: band {band.describe()} is not computed; bands: "
                f"{', '.join(b.describe() for b in self.settling_bands)}"
            ) from None

    def with_bands(self, bands) -> "MetricsConfig":
        extra = tuple(dict.fromkeys(b for b in bands if b not in self.settling_bands))
        if not extra:
            return self
        return dataclasses.replace(self, settling_bands=(*self.settling_bands, *extra))


class Metrics(eqx.Module):
    """Metrics of one closed-loop run (see the module docstring for definitions).

    Per-segment arrays have the segment axis last (``settling_time`` and ``settled``:
    ``[..., segment, band]``); the static fields say what each index means.
    """

    overshoot: jax.Array
    undershoot: jax.Array
    peak_deviation: jax.Array
    steady_state_error: jax.Array
    settling_time: jax.Array
    settled: jax.Array
    rise_time: jax.Array
    itae: jax.Array
    duty_variation: jax.Array
    saturation_time: jax.Array
    peak_current: jax.Array
    diverged: jax.Array
    solver_failures: jax.Array
    segment_kinds: tuple[SegmentKind, ...] = eqx.field(static=True)
    durations: tuple[float, ...] = eqx.field(static=True)
    bands: tuple[Band, ...] = eqx.field(static=True)
    control_period: float = eqx.field(static=True)

    @property
    def t_end(self) -> float:
        return float(sum(self.durations))

    @property
    def n_periods(self) -> int:
        return round(self.t_end / self.control_period)

    @property
    def effort_activity(self):
        """Total variation of the input per second of run (input units / s)."""
        return self.duty_variation / self.t_end

    def mask(self, kinds) -> np.ndarray:
        """Boolean mask over segments whose kind is in ``kinds``."""
        return np.array([k in kinds for k in self.segment_kinds])

    def worst_segment(self, values, kinds, fill=0.0):
        """``max`` over the segments of ``kinds`` (``fill`` when none), batch axes kept."""
        mask = self.mask(kinds)
        xp = np if isinstance(values, np.ndarray | np.generic) else jnp  # host: no compile
        if not mask.any():
            return xp.full(xp.shape(values)[:-1], fill, xp.result_type(values))
        return xp.max(xp.where(mask, values, -np.inf), axis=-1)

    def settling(self, band: Band):
        """``(settling_time, settled)`` per segment for ``band`` (``[..., segment]``)."""
        b = self.bands.index(band)
        return self.settling_time[..., b], self.settled[..., b]

    def summary(self) -> dict[str, float]:
        """Worst-case scalars (host floats) over segments and batch members.

        ``overshoot``, ``undershoot``, ``settling_time`` and ``rise_time`` cover the
        start-up and reference steps, ``peak_deviation`` and ``recovery_time`` the
        disturbance segments (first band), ``steady_state_error`` every segment.
        """
        ref, dist = self.mask(REFERENCE_CHANGES), self.mask({SegmentKind.DISTURBANCE})
        ts = np.asarray(self.settling_time)[..., 0]
        settled = np.asarray(self.settled)[..., 0]

        def worst(values, mask):
            v = np.asarray(values)
            return float(np.max(v[..., mask])) if mask.any() else 0.0

        return {
            "overshoot": worst(self.overshoot, ref),
            "undershoot": worst(self.undershoot, ref),
            "peak_deviation": worst(self.peak_deviation, dist),
            "steady_state_error": float(np.max(self.steady_state_error)),
            "settling_time": worst(ts, ref),
            "recovery_time": worst(ts, dist),
            "settled": bool(np.all(settled)),
            "rise_time": worst(self.rise_time, ref),
            "itae": float(np.max(self.itae)),
            "duty_variation": float(np.max(self.duty_variation)),
            "effort_activity": float(np.max(self.duty_variation)) / self.t_end,
            "saturation_time": float(np.max(self.saturation_time)),
            "peak_current": float(np.max(self.peak_current)),
            "diverged": bool(np.any(self.diverged)),
            "solver_failures": int(np.max(self.solver_failures)),
        }


class SegmentTable(eqx.Module):
    """Per-period segment bookkeeping derived (in numpy) from a scenario's timing."""

    k: np.ndarray
    seg: np.ndarray
    tau: np.ndarray
    first: np.ndarray
    last: np.ndarray
    in_window: np.ndarray
    n_window: np.ndarray
    durations: np.ndarray
    kinds: tuple[SegmentKind, ...] = eqx.field(static=True)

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
            last=k == ends[seg] - 1,
            in_window=in_window,
            n_window=win,
            durations=lengths * dt,
            kinds=scenario.segment_kinds,
        )

    @property
    def is_reference_change(self) -> np.ndarray:
        return np.array([k.reference_change for k in self.kinds])


def held(value, tau):
    """``value``, bit for bit, written as ``value * (1 + 0 * tau)``: ``tau`` is the
    period's time in its segment from the scanned table (finite, so the factor is
    exactly 1: ``-0.0``, infinities and quiet NaN come through as they are, a signalling
    NaN quieted, a subnormal as a zero of its sign, as from any other operation of
    XLA:CPU's, which flushes them: only a host-given subnormal initial state, frozen by
    a run that diverges at once, comes out as 0; the factor is cast to ``value``'s
    type, which stays as it is). Its derivative in ``value`` is exactly 1.

    For a loop carry that its update keeps where a condition holds (``where(c, new,
    old)``, a NaN-propagating running maximum): with the carry itself as the kept
    operand, XLA:CPU's code keeps it by a masked store into the carry's buffer
    (``vmaskmovps``; on AMD's Zen cores a slow instruction; seen in the disassembly of
    the swarm program's loop); as this product, which neither XLA nor LLVM folds, the
    update is a blend and a plain store (``benchmarks/throughput.py
    --against``: the README's figures). The product can still change how XLA fuses
    the computations around it, and with them a rounding, so each use is tested by
    its programs' bits: ``tests/test_metrics.py`` (a swarm, a frozen run) and
    ``tests/test_tuning.py`` (the swarm on 1, 2 and 8 devices)."""
    return value * jnp.asarray(1.0 + 0.0 * tau, jnp.result_type(value))


class SegmentState(eqx.Module):
    """Online metrics of the segment in progress (scalars)."""

    direction: jax.Array
    y_start: jax.Array
    travel: jax.Array
    crossed: jax.Array
    overshoot: jax.Array
    undershoot: jax.Array
    peak_deviation: jax.Array
    last_out: tuple
    window_sum: jax.Array
    t_low: jax.Array
    t_high: jax.Array

    @classmethod
    def start(cls, reference_change, y0, r0, n_bands: int) -> "SegmentState":
        """A fresh segment whose first sample is ``(y0, r0)``; ``reference_change`` may
        be traced (the kind of the segment at the scanned index)."""
        f = jnp.result_type(float)
        z = jnp.zeros((), f)
        y0, r0 = jnp.asarray(y0, f), jnp.asarray(r0, f)
        direction = jnp.where(reference_change & (y0 > r0), -1.0, 1.0).astype(f)
        return cls(
            direction=direction,
            y_start=y0,
            travel=jnp.where(reference_change, r0 - y0, 0.0).astype(f),
            # a disturbance starts at the reference: every dip below it counts
            crossed=~reference_change | (direction * (y0 - r0) >= 0),
            overshoot=z,
            undershoot=z,
            peak_deviation=z,
            last_out=tuple(z for _ in range(n_bands)),
            window_sum=z,
            t_low=jnp.full((), jnp.inf, f),
            t_high=jnp.full((), jnp.inf, f),
        )

    def update(self, y, r, rel, absrel, tau, in_window, dt, config: MetricsConfig):
        signed = self.direction * rel
        crossed = self.crossed | (signed >= 0)
        wrong_way = -self.direction * (y - self.y_start) / jnp.abs(r)
        dip = jnp.where(crossed, -signed, wrong_way)
        abserr = absrel * jnp.abs(r)
        progress = (y - self.y_start) / jnp.where(self.travel == 0, 1.0, self.travel)
        lo, hi = config.rise_limits
        t_low, t_high = held(self.t_low, tau), held(self.t_high, tau)
        return SegmentState(
            direction=self.direction,
            y_start=self.y_start,
            travel=self.travel,
            crossed=crossed,
            # (each kept value through `held`: a blend, not a masked store)
            overshoot=jnp.maximum(held(self.overshoot, tau), signed),
            undershoot=jnp.maximum(held(self.undershoot, tau), dip),
            peak_deviation=jnp.maximum(held(self.peak_deviation, tau), absrel),
            last_out=tuple(
                jnp.where(band.outside(absrel, abserr), tau + dt, held(last, tau))
                for band, last in zip(config.settling_bands, self.last_out)
            ),
            window_sum=self.window_sum + jnp.where(in_window, rel, 0.0),
            t_low=jnp.where(jnp.isinf(t_low) & (progress >= lo), tau, t_low),
            t_high=jnp.where(jnp.isinf(t_high) & (progress >= hi), tau, t_high),
        )


class RunAccumulator(eqx.Module):
    """Online metrics over the whole run."""

    itae: jax.Array
    duty_variation: jax.Array
    saturated: jax.Array
    peak_current: jax.Array
    diverged: jax.Array
    solver_failures: jax.Array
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
            solver_failures=jnp.zeros((), jnp.int32),
            u_prev=z,
        )

    def update(self, k, absrel, finite, tau, u, u_cmd, current, bounds, dt, config):
        lo, hi = bounds
        return RunAccumulator(
            itae=self.itae + tau * absrel * dt,
            duty_variation=self.duty_variation + jnp.where(k > 0, jnp.abs(u - self.u_prev), 0.0),
            saturated=self.saturated + ((u_cmd < lo) | (u_cmd > hi)).astype(jnp.int32),
            # (not through `held`: no masked store here, and the product changed how
            # XLA fused the state's computation into this update for some lane counts:
            # the swarm on 8 devices then moved by 9e-6 from its value on one)
            peak_current=jnp.maximum(self.peak_current, jnp.abs(current)),
            diverged=self.diverged | ~finite | (absrel > config.divergence),
            solver_failures=self.solver_failures,
            u_prev=u,
        )

    def after_step(self, state_finite, solver_ok) -> "RunAccumulator":
        """Fold in the plant step: a non-finite state diverges, a failed solve counts."""
        return eqx.tree_at(
            lambda a: (a.diverged, a.solver_failures),
            self,
            (
                self.diverged | ~state_finite,
                self.solver_failures + (~jnp.asarray(solver_ok)).astype(jnp.int32),
            ),
        )


class MetricState(eqx.Module):
    """The online metric carry of one run: the segment in progress and, per segment,
    what has been accumulated (arrays of length ``n_segments``)."""

    current: SegmentState
    done: SegmentState  # the same fields with a leading segment axis
    run: RunAccumulator

    @classmethod
    def init(cls, table: SegmentTable, y0, r0, config: MetricsConfig) -> "MetricState":
        n_seg = len(table.kinds)
        cur = SegmentState.start(jnp.asarray(True), y0, r0, len(config.settling_bands))
        done = jax.tree.map(lambda a: jnp.broadcast_to(a, (n_seg, *jnp.shape(a))), cur)
        return cls(current=cur, done=done, run=RunAccumulator.init())

    def update(self, step, y, r, rel, absrel, dt, config: MetricsConfig) -> "MetricState":
        """One sample; ``step = (k, seg, tau, in_window, first, last, reference_change)``.

        A segment starts fresh at its ``first`` period and its figures go into ``done``
        at its ``last``, each in a conditional on the scanned flag (the same for every
        lane of a swarm): not a select of every field and a write into every lane's
        per-segment arrays each period."""
        _, seg, tau, in_window, first, last, reference_change = step
        n_bands = len(config.settling_bands)
        cur = jax.lax.cond(
            first,
            lambda: SegmentState.start(reference_change, y, r, n_bands),
            lambda: self.current,
        )
        cur = cur.update(y, r, rel, absrel, tau, in_window, dt, config)
        done = jax.lax.cond(
            last,
            lambda: jax.tree.map(lambda d, c: d.at[seg].set(c), self.done, cur),
            lambda: self.done,
        )
        return MetricState(current=cur, done=done, run=self.run)

    def finalize(self, table: SegmentTable, config: MetricsConfig, dt: float) -> Metrics:
        d, run = self.done, self.run
        durations = jnp.asarray(table.durations)
        last_out = jnp.stack(d.last_out, axis=-1)  # (segment, band)
        ref = jnp.asarray(table.is_reference_change)
        rise = jnp.where(jnp.isinf(d.t_high), durations, d.t_high - d.t_low)
        return Metrics(
            overshoot=jnp.maximum(d.overshoot, 0.0),
            undershoot=jnp.maximum(d.undershoot, 0.0),
            peak_deviation=d.peak_deviation,
            steady_state_error=jnp.abs(d.window_sum / jnp.asarray(table.n_window)),
            settling_time=last_out,
            settled=last_out < durations[:, None] - 0.5 * dt,
            rise_time=jnp.where(ref & (d.travel != 0), rise, 0.0),
            itae=run.itae,
            duty_variation=run.duty_variation,
            saturation_time=run.saturated * dt,
            peak_current=run.peak_current,
            diverged=run.diverged,
            solver_failures=run.solver_failures,
            segment_kinds=table.kinds,
            durations=tuple(float(x) for x in table.durations),
            bands=config.settling_bands,
            control_period=dt,
        )


def relative_error(y, r, config: MetricsConfig):
    """``(rel, |rel|, finite)`` with non-finite errors replaced by a diverged value."""
    rel = (y - r) / jnp.abs(r)
    finite = jnp.isfinite(rel)
    rel = jnp.where(finite, rel, config.divergence * 2.0)
    return rel, jnp.abs(rel), finite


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
    n_seg = len(table.durations)
    os_, us_, pd, ess, rise = (np.zeros(n_seg) for _ in range(5))
    ts = np.zeros((n_seg, len(config.settling_bands)))
    rise_lo, rise_hi = config.rise_limits
    for s, kind in enumerate(table.kinds):
        idx = np.flatnonzero(table.seg == s)
        es, ys, rs = e[idx], y[idx], r[idx]
        d = (-1.0 if es[0] > 0 else 1.0) if kind.reference_change else 1.0
        os_[s] = max(0.0, np.max(d * es))
        pd[s] = np.max(np.abs(es))
        if kind.reference_change:
            reached = np.flatnonzero(d * es >= 0)
            dip = np.max(-d * es[reached[0] :]) if reached.size else 0.0
            wrong_way = np.max(-d * (ys - ys[0]) / np.abs(rs))
            us_[s] = max(0.0, dip, wrong_way)
        else:
            us_[s] = max(0.0, np.max(-es))
        ess[s] = abs(np.mean(es[table.in_window[idx]]))
        travel = rs[0] - ys[0]
        if kind.reference_change and travel != 0:
            prog = (ys - ys[0]) / travel
            i_lo, i_hi = np.flatnonzero(prog >= rise_lo), np.flatnonzero(prog >= rise_hi)
            rise[s] = (i_hi[0] - i_lo[0]) * dt if i_hi.size else table.durations[s]
        for b, band in enumerate(config.settling_bands):
            err = np.abs(ys - rs) if band.absolute else np.abs(es)
            out = np.flatnonzero(err > band.value)
            ts[s, b] = (out[-1] + 1) * dt if out.size else 0.0
    du = np.abs(np.diff(u))
    state_ok = np.asarray(trajectory.get("next_state_finite", True))
    return Metrics(
        overshoot=os_,
        undershoot=us_,
        peak_deviation=pd,
        steady_state_error=ess,
        settling_time=ts,
        settled=ts < table.durations[:, None] - 0.5 * dt,
        rise_time=rise,
        itae=float(np.sum(table.tau * np.abs(e) * dt)),
        duty_variation=float(np.sum(du)),
        saturation_time=float(np.sum((u_cmd < lo) | (u_cmd > hi)) * dt),
        peak_current=float(np.max(np.abs(cur))),
        diverged=bool(
            np.any(~finite) or np.any(np.abs(e) > config.divergence) or not np.all(state_ok)
        ),
        solver_failures=0,
        segment_kinds=table.kinds,
        durations=tuple(float(x) for x in table.durations),
        bands=config.settling_bands,
        control_period=dt,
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
