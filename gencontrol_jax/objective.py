"""Specification, weights and the scalar objective J.

A :class:`Spec` is a set of :class:`Limit` s, each on one :class:`Quantity` (overshoot,
settling time, phase margin, ...), optionally restricted to segments of some kinds
(start-up, reference step, disturbance) and, for a time, measured to a settling
:class:`~gencontrol_jax.metrics.Band`. Every limit is checked on the worst case:
the worst segment it applies to and the worst batch member.

**J** is a sum of named, dimensionless terms (:meth:`Objective.terms`), each
normalised so that its scale is documented:

- a *shape* term for each of overshoot, undershoot, peak deviation, steady-state
  error, settling time and recovery time: ``weight * value / limit`` for every limit
  the spec sets on it, so **1.0 (times the weight) means the worst case sits exactly
  at its limit**; a quantity with no limit uses the reference scale in
  :data:`DEFAULT_SCALES` instead (5 % for the excursions, 2 % for the steady-state
  error, 5 % of the segment length for the times, averaged over segments);
- ``itae``: ``weight * ITAE / itae_scale``; ``chattering``: ``weight * mean |u_k -
  u_{k-1}| per period / chattering_scale``; ``saturation``: ``weight * fraction of
  the time saturated``;
- ``penalty``: ``weight * sum_j violation_j``, ``violation_j = max(0, value / limit - 1)``
  for an upper limit and ``max(0, 1 - value / limit)`` for a lower one (each capped
  at 100), over every limit including the frequency-domain ones;
- ``divergence``: ``weight`` when the run diverged.

Limits and weights are arrays in the pytree (not static), so a new weight or limit
value reuses the compiled swarm cost.
"""

import dataclasses
import enum
from collections.abc import Mapping
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._validation import concrete
from .metrics import (
    ALL_SEGMENTS,
    REFERENCE_CHANGES,
    Band,
    Metrics,
    MetricsConfig,
    SegmentKind,
)


class Quantity(enum.StrEnum):
    """Everything a spec limit can bound."""

    OVERSHOOT = "overshoot"
    UNDERSHOOT = "undershoot"
    PEAK_DEVIATION = "peak_deviation"
    STEADY_STATE_ERROR = "steady_state_error"
    SETTLING_TIME = "settling_time"
    RECOVERY_TIME = "recovery_time"
    RISE_TIME = "rise_time"
    SETTLING_TIME_MIN = "settling_time_min"
    PEAK_CURRENT = "peak_current"
    EFFORT_ACTIVITY = "effort_activity"
    PHASE_MARGIN = "phase_margin"
    GAIN_MARGIN = "gain_margin"
    SENSITIVITY_PEAK = "sensitivity_peak"
    MAX_POLE_REAL = "max_pole_real"


@dataclass(frozen=True)
class QuantityInfo:
    """How a quantity is measured and bounded.

    ``upper``: met when the value is below the limit (else above); ``scope``: the
    segment kinds it applies to by default (``None``: the whole run); ``banded``: a
    time measured to a settling band; ``fraction``: a fraction of ``|reference|``.
    """

    text: str
    upper: bool = True
    unit: str = ""
    scope: frozenset | None = None
    banded: bool = False
    fraction: bool = False
    linear: bool = False


DISTURBANCES = frozenset({SegmentKind.DISTURBANCE})
QUANTITIES: dict[Quantity, QuantityInfo] = {
    Quantity.OVERSHOOT: QuantityInfo("overshoot", scope=REFERENCE_CHANGES, fraction=True),
    Quantity.UNDERSHOOT: QuantityInfo("undershoot", scope=REFERENCE_CHANGES, fraction=True),
    Quantity.PEAK_DEVIATION: QuantityInfo("peak deviation", scope=DISTURBANCES, fraction=True),
    Quantity.STEADY_STATE_ERROR: QuantityInfo(
        "steady-state error", scope=ALL_SEGMENTS, fraction=True
    ),
    Quantity.SETTLING_TIME: QuantityInfo(
        "settling time", unit="s", scope=REFERENCE_CHANGES, banded=True
    ),
    Quantity.RECOVERY_TIME: QuantityInfo(
        "recovery time", unit="s", scope=DISTURBANCES, banded=True
    ),
    Quantity.RISE_TIME: QuantityInfo("rise time", unit="s", scope=REFERENCE_CHANGES),
    Quantity.SETTLING_TIME_MIN: QuantityInfo(
        "settling time",
        upper=False,
        unit="s",
        scope=frozenset({SegmentKind.STARTUP}),
        banded=True,
    ),
    Quantity.PEAK_CURRENT: QuantityInfo("peak current", unit="A"),
    Quantity.EFFORT_ACTIVITY: QuantityInfo("input activity", unit="input/s"),
    Quantity.PHASE_MARGIN: QuantityInfo("phase margin", upper=False, unit="deg", linear=True),
    Quantity.GAIN_MARGIN: QuantityInfo("gain margin", upper=False, unit="dB", linear=True),
    Quantity.SENSITIVITY_PEAK: QuantityInfo("sensitivity peak Ms", linear=True),
    Quantity.MAX_POLE_REAL: QuantityInfo("slowest closed-loop pole Re s", unit="1/s", linear=True),
}
# kept for callers that test membership by name
UPPER_LIMITS = tuple(q.value for q, i in QUANTITIES.items() if i.upper)
LOWER_LIMITS = tuple(q.value for q, i in QUANTITIES.items() if not i.upper)
LINEAR_LIMITS = tuple(q.value for q, i in QUANTITIES.items() if i.linear)
UNITS = {q.value: i.unit for q, i in QUANTITIES.items() if i.unit}
DEFAULT_BAND = Band(0.02)

# reference scales of the shape terms of J for a quantity the spec sets no limit on
DEFAULT_SCALES = {
    Quantity.OVERSHOOT: 0.05,
    Quantity.UNDERSHOOT: 0.05,
    Quantity.PEAK_DEVIATION: 0.05,
    Quantity.STEADY_STATE_ERROR: 0.02,
    Quantity.SETTLING_TIME: "5 % of the segment length",
    Quantity.RECOVERY_TIME: "5 % of the segment length",
}


def _segments(value, where: str) -> frozenset | None:
    if value is None:
        return None
    if isinstance(value, frozenset | set):
        items = list(value)
    elif isinstance(value, str):
        if value == "all":
            return ALL_SEGMENTS
        items = [value]
    else:
        items = list(value)
    try:
        return frozenset(SegmentKind(v) for v in items)
    except ValueError:
        raise ValueError(
            f"{where}.segments must name segment kinds {[k.value for k in SegmentKind]} "
            f"or 'all', got {value!r}"
        ) from None


class Limit(eqx.Module):
    """One limit: ``value`` (traced), and where it applies.

    - ``band``: for settling and recovery times, the band they are measured to
      (``0.02``, ``"1 %"``, ``"0.5 V"``; default 2 %).
    - ``segments``: the segment kinds it applies to (``"startup"``,
      ``"reference_step"``, ``"disturbance"``, a list of them or ``"all"``); default
      the quantity's own scope (overshoot: start-up and reference steps; peak
      deviation and recovery time: disturbances; ...).

    Example: "start-up within 150 ms to 2 %, and back within 1 % in 50 ms after a
    load step"::

        Spec(settling_time=Limit(0.15, band=0.02, segments="startup"),
             recovery_time=Limit(0.05, band="1 %"))
    """

    value: jax.Array
    band: Band | None = eqx.field(static=True, default=None)
    segments: frozenset | None = eqx.field(static=True, default=None)

    def __init__(self, value, band=None, segments=None):
        v = concrete(value)
        if v is not None and not np.all(np.isfinite(v)):
            raise ValueError(f"Limit: the value must be finite, got {value}")
        self.value = jnp.asarray(value, jnp.result_type(float))
        self.band = None if band is None else Band.parse(band)
        self.segments = _segments(segments, "Limit")

    @property
    def host_value(self) -> float:
        return float(np.asarray(self.value))


def _limits(quantity: Quantity):
    """Converter of a Spec field: ``None``, a number, a :class:`Limit`, a mapping
    ``{limit, band, segments}`` or a list of those -> a tuple of Limits (or None)."""
    info = QUANTITIES[quantity]

    def one(v, where):
        if isinstance(v, Limit):
            lim = v
        elif isinstance(v, Mapping):
            extra = set(v) - {"limit", "band", "segments"}
            if extra or "limit" not in v:
                raise ValueError(f"{where} takes keys limit, band, segments; got {sorted(v)}")
            if not isinstance(v["limit"], int | float) or isinstance(v["limit"], bool):
                raise ValueError(f"{where}.limit must be a number, got {v['limit']!r}")
            try:
                lim = Limit(v["limit"], v.get("band"), _segments(v.get("segments"), where))
            except ValueError as e:
                raise ValueError(f"{where}: {str(e).removeprefix('Band: ')}") from None
        elif isinstance(v, int | float | np.floating | jax.Array) and not isinstance(v, bool):
            lim = Limit(v)
        else:
            raise ValueError(f"{where} must be a number, a Limit or a table, got {v!r}")
        if lim.band is not None and not info.banded:
            raise ValueError(f"{where}: a band applies to settling and recovery times only")
        if lim.segments is not None and info.scope is None:
            raise ValueError(f"{where} is a whole-run quantity: it takes no segments")
        band = lim.band if lim.band is not None else (DEFAULT_BAND if info.banded else None)
        scope = lim.segments if lim.segments is not None else info.scope
        return Limit(lim.value, band, scope)

    def convert(value):
        where = f"Spec: {quantity.value}"
        if value is None:
            return None
        if isinstance(value, tuple | list):
            if not value:
                return None
            return tuple(one(v, f"{where}[{i}]") for i, v in enumerate(value))
        return (one(value, where),)

    return convert


def _limit_field(quantity: Quantity, default=None):
    return eqx.field(default=default, converter=_limits(quantity))


@dataclass(frozen=True)
class LimitRef:
    """A limit of a spec with its key (``"settling_time"``, or
    ``"settling_time[startup, 1 %]"`` where a quantity has several or a non-default
    scope or band)."""

    key: str
    quantity: Quantity
    limit: Limit

    @property
    def info(self) -> QuantityInfo:
        return QUANTITIES[self.quantity]

    @property
    def kind(self) -> str:
        return "max" if self.info.upper else "min"


class Spec(eqx.Module):
    """Design specification: limits on quantities (see :class:`Quantity`).

    Defaults are the paper's: overshoot < 5 % (start-up and reference steps), peak
    deviation < 5 % after a disturbance (the load steps), steady-state error < 2 %.
    Every field takes a number (the limit, on the quantity's default segments and
    band), a :class:`Limit`, a mapping ``{"limit", "band", "segments"}`` or a list of
    them; ``None`` leaves the quantity unconstrained.

    Upper limits (met when the worst value is below): ``overshoot``, ``undershoot``,
    ``peak_deviation``, ``steady_state_error`` (fractions of ``|reference|``),
    ``settling_time`` (reference changes) and ``recovery_time`` (after disturbances)
    in s to their band (default 2 %), ``rise_time`` (s, 10-90 %), ``peak_current``
    (A), ``effort_activity`` (total variation of the input per second),
    ``sensitivity_peak`` (Ms) and ``max_pole_real`` (1/s: every closed-loop pole's
    continuous-equivalent real part below it). Lower limits (met when above):
    ``settling_time_min`` (s, the start-up settling time: not faster than this),
    ``phase_margin`` (deg), ``gain_margin`` (dB). The last four come from the loop's
    linear analysis (:mod:`gencontrol_jax.analysis`). ``steady_window``: the fraction
    of each segment the steady-state error is averaged over. ``operations_per_step``:
    fewer than this many operations per control step in the controller's traced law (what
    its C export executes; checked once per candidate, not simulated).
    """

    overshoot: tuple | None = _limit_field(Quantity.OVERSHOOT, 0.05)
    steady_state_error: tuple | None = _limit_field(Quantity.STEADY_STATE_ERROR, 0.02)
    peak_deviation: tuple | None = _limit_field(Quantity.PEAK_DEVIATION, 0.05)
    undershoot: tuple | None = _limit_field(Quantity.UNDERSHOOT)
    settling_time: tuple | None = _limit_field(Quantity.SETTLING_TIME)
    recovery_time: tuple | None = _limit_field(Quantity.RECOVERY_TIME)
    rise_time: tuple | None = _limit_field(Quantity.RISE_TIME)
    settling_time_min: tuple | None = _limit_field(Quantity.SETTLING_TIME_MIN)
    peak_current: tuple | None = _limit_field(Quantity.PEAK_CURRENT)
    effort_activity: tuple | None = _limit_field(Quantity.EFFORT_ACTIVITY)
    phase_margin: tuple | None = _limit_field(Quantity.PHASE_MARGIN)
    gain_margin: tuple | None = _limit_field(Quantity.GAIN_MARGIN)
    sensitivity_peak: tuple | None = _limit_field(Quantity.SENSITIVITY_PEAK)
    max_pole_real: tuple | None = _limit_field(Quantity.MAX_POLE_REAL)
    steady_window: float = eqx.field(static=True, default=0.1)
    # the controller's cost, not a simulated quantity: operations per control step of
    # its traced law (gencontrol_jax.codegen.controller_cost), checked once per candidate
    operations_per_step: int | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        ops = self.operations_per_step
        if ops is not None and (isinstance(ops, bool) or not isinstance(ops, int) or ops < 1):
            raise ValueError(f"Spec: operations_per_step must be a whole number >= 1, got {ops!r}")
        for ref in self.limits():
            v = concrete(ref.limit.value)
            if v is None:
                continue
            v = float(v)
            name = ref.key
            if ref.quantity is Quantity.MAX_POLE_REAL:
                continue
            if not v > 0:
                unit = ref.info.unit
                what = f"in {unit}" if unit else "a fraction, 0.05 = 5 %"
                raise ValueError(f"Spec: {name} must be > 0 ({what}), got {v:g}")
            if ref.quantity is Quantity.SENSITIVITY_PEAK and v <= 1:
                raise ValueError(f"Spec: sensitivity_peak must be > 1 (Ms >= 1 always), got {v:g}")
        if not 0 < self.steady_window <= 1:
            raise ValueError(
                f"Spec: steady_window must be a fraction of a segment in (0, 1], "
                f"got {self.steady_window}"
            )
        lo, hi = self.value(Quantity.SETTLING_TIME_MIN), self.value(Quantity.SETTLING_TIME)
        if lo is not None and hi is not None and lo >= hi:
            raise ValueError(
                f"Spec: settling_time_min ({lo:g} s) must be below settling_time ({hi:g} s)"
            )

    # -- what the spec holds ----------------------------------------------------------
    def limits(self) -> list[LimitRef]:
        """Every limit with its key, in field order."""
        out = []
        for q, info in QUANTITIES.items():
            lims = getattr(self, q.value)
            if not lims:
                continue
            for lim in lims:
                default = (lim.segments == info.scope) and (
                    not info.banded or lim.band == DEFAULT_BAND
                )
                if len(lims) == 1 and default:
                    key = q.value
                else:
                    parts = []
                    if lim.segments != info.scope:
                        parts.append(
                            "all"
                            if lim.segments == ALL_SEGMENTS
                            else "+".join(sorted(k.value for k in lim.segments))
                        )
                    if info.banded and lim.band != DEFAULT_BAND:
                        parts.append(lim.band.describe())
                    key = f"{q.value}[{', '.join(parts) or len(out)}]"
                out.append(LimitRef(key, q, lim))
        return out

    def value(self, quantity: Quantity | str) -> float | None:
        """The (first) limit on ``quantity`` as a host float, or ``None``."""
        lims = getattr(self, Quantity(quantity).value)
        return lims[0].host_value if lims else None

    @staticmethod
    def kind(name: str) -> str:
        """``"max"`` for an upper limit, ``"min"`` for a lower one (by quantity name or key)."""
        return "max" if QUANTITIES[Quantity(name.split("[")[0])].upper else "min"

    @property
    def needs_linear(self) -> bool:
        """Does a limit need the loop's linear analysis?"""
        return any(ref.info.linear for ref in self.limits())

    def bands(self) -> tuple[Band, ...]:
        """The settling bands the limits are measured to."""
        return tuple(dict.fromkeys(r.limit.band for r in self.limits() if r.limit.band))

    def metrics_config(self, base: MetricsConfig | None = None) -> MetricsConfig:
        """A metrics config that computes every band and the steady window of this spec."""
        base = base or MetricsConfig(steady_window=self.steady_window)
        if base.steady_window != self.steady_window:
            base = dataclasses.replace(base, steady_window=self.steady_window)
        return base.with_bands(self.bands())

    def describe(self, key: str) -> str:
        """``"settling time (startup, 1 % band) < 0.05 s"``-style text of one limit."""
        ref = next((r for r in self.limits() if r.key == key), None)
        if ref is None:
            raise KeyError(f"Spec: no limit {key!r}")
        return describe_limit(ref)

    def applicable(self, metrics: Metrics) -> list[LimitRef]:
        """The limits that apply to a run with these segments (a disturbance limit on
        a run without disturbances does not)."""
        kinds = set(metrics.segment_kinds)
        return [r for r in self.limits() if r.limit.segments is None or r.limit.segments & kinds]

    # -- measuring --------------------------------------------------------------------
    def measure(self, ref: LimitRef, m: Metrics, figures=None, *, unsettled=jnp.inf):
        """The value the limit is checked against for each run (jittable; batch axes
        kept). An unsettled segment counts as ``unsettled`` for a settling limit."""
        q, lim = ref.quantity, ref.limit
        if q is Quantity.OVERSHOOT:
            return m.worst_segment(m.overshoot, lim.segments)
        if q is Quantity.UNDERSHOOT:
            return m.worst_segment(m.undershoot, lim.segments)
        if q is Quantity.PEAK_DEVIATION:
            return m.worst_segment(m.peak_deviation, lim.segments)
        if q is Quantity.STEADY_STATE_ERROR:
            return m.worst_segment(m.steady_state_error, lim.segments)
        if q in (Quantity.SETTLING_TIME, Quantity.RECOVERY_TIME):
            ts, settled = m.settling(lim.band)
            return m.worst_segment(jnp.where(settled, ts, unsettled), lim.segments)
        if q is Quantity.SETTLING_TIME_MIN:
            ts, _ = m.settling(lim.band)
            return -m.worst_segment(-ts, lim.segments, fill=-jnp.inf)
        if q is Quantity.RISE_TIME:
            return m.worst_segment(m.rise_time, lim.segments)
        if q is Quantity.PEAK_CURRENT:
            return m.peak_current
        if q is Quantity.EFFORT_ACTIVITY:
            return m.effort_activity
        if figures is None:
            raise ValueError(f"Spec: {ref.key} needs the loop's linear figures")
        return getattr(figures, q.value)

    def check(self, metrics: Metrics, figures=None) -> dict[str, dict]:
        """Per-limit ``{"value", "limit", "kind", "passed", "unit", "text"}`` on the worst
        case (host floats), plus ``"stable"``.

        ``figures``: the loop's linear figures (needed when a linear limit is set).
        """
        out = {}
        for ref in self.applicable(metrics):
            v = np.asarray(self.measure(ref, metrics, figures))
            v = np.where(np.isnan(v), np.inf if ref.info.upper else -np.inf, v)
            value = float(np.max(v)) if ref.info.upper else float(np.min(v))
            lim = ref.limit.host_value
            ok = value < lim if ref.info.upper else value > lim
            out[ref.key] = {
                "value": value,
                "limit": lim,
                "kind": ref.kind,
                "passed": bool(ok),
                "unit": ref.info.unit,
                "text": describe_limit(ref),
            }
        diverged = bool(np.any(np.asarray(metrics.diverged)))
        unstable = figures is not None and not linear_stable(figures)
        out["stable"] = {
            "value": float(diverged or unstable),
            "limit": 0.5,
            "kind": "max",
            "passed": not (diverged or unstable),
            "unit": "",
            "text": "closed loop stable (no divergence"
            + (", linearised loop stable)" if figures is not None else ")"),
        }
        return out

    def passed(self, metrics: Metrics, figures=None) -> bool:
        return all(v["passed"] for v in self.check(metrics, figures).values())


def linear_stable(figures) -> bool:
    """The linearised loop is stable: every pole inside the unit circle, apart from
    poles at z = 1 that belong to integral or adaptation states (see
    :func:`gencontrol_jax.analysis.linear.loop_figures`)."""
    return bool(np.all(np.asarray(figures.spectral_radius) < 1.0))


def describe_limit(ref: LimitRef) -> str:
    info, lim = ref.info, ref.limit
    op = "<" if info.upper else ">"
    v = lim.host_value
    value = f"{100 * v:.3g} % of the reference" if info.fraction else f"{v:.3g} {info.unit}"
    where = []
    if lim.segments is not None and lim.segments != info.scope:
        where.append(
            "all segments"
            if lim.segments == ALL_SEGMENTS
            else " and ".join(sorted(k.value.replace("_", " ") for k in lim.segments))
        )
    if info.banded:
        where.append(f"{lim.band.describe()} band")
    text = info.text + (f" ({', '.join(where)})" if where else "")
    return f"{text} {op} {value}".rstrip()


def spec_values(metrics: Metrics, figures=None, spec: Spec | None = None) -> dict[str, float]:
    """Worst-case host values of every quantity: the summary of ``metrics`` (default
    scopes and first band) plus the linear figures, and every limit of ``spec``."""
    out = dict(metrics.summary())
    ts = np.asarray(metrics.settling_time)[..., 0]
    out["settling_time_min"] = float(np.min(ts[..., 0])) if ts.size else 0.0
    if figures is not None:
        pm = np.asarray(figures.phase_margin)
        gm = np.asarray(figures.gain_margin)
        out["phase_margin"] = float(np.min(np.where(np.isnan(pm), -np.inf, pm)))
        out["gain_margin"] = float(np.min(np.where(np.isnan(gm), -np.inf, gm)))
        out["sensitivity_peak"] = float(np.max(np.nan_to_num(figures.sensitivity_peak, nan=np.inf)))
        out["max_pole_real"] = float(np.max(np.nan_to_num(figures.max_pole_real, nan=np.inf)))
        out["linear_stable"] = linear_stable(figures)
    if spec is not None:
        out.update({k: c["value"] for k, c in spec.check(metrics, figures).items()})
    return out


def _array(v):
    return jnp.asarray(v, jnp.result_type(float))


class Weights(eqx.Module):
    """Weights of the dimensionless terms of J (arrays: changing one does not recompile).

    ``overshoot``, ``undershoot``, ``peak_deviation``, ``steady_state_error``,
    ``settling`` (settling time) and ``recovery`` (recovery time) weigh the shape
    terms (``value / limit``); ``itae`` the ``itae / itae_scale`` term (default
    ``1e-4 s^2``, the paper's scale); ``chattering`` the mean ``|u_k - u_{k-1}|`` per
    period over ``chattering_scale`` (default 0.01, a duty step of 1 %);
    ``saturation`` the fraction of time saturated; ``penalty`` the summed relative
    violation of every limit; ``divergence`` is added when the run diverged.
    """

    overshoot: jax.Array = eqx.field(default=1.0, converter=_array)
    undershoot: jax.Array = eqx.field(default=1.0, converter=_array)
    peak_deviation: jax.Array = eqx.field(default=1.0, converter=_array)
    steady_state_error: jax.Array = eqx.field(default=1.0, converter=_array)
    settling: jax.Array = eqx.field(default=1.0, converter=_array)
    recovery: jax.Array = eqx.field(default=1.0, converter=_array)
    itae: jax.Array = eqx.field(default=1.0, converter=_array)
    chattering: jax.Array = eqx.field(default=1.0, converter=_array)
    saturation: jax.Array = eqx.field(default=0.1, converter=_array)
    penalty: jax.Array = eqx.field(default=10.0, converter=_array)
    divergence: jax.Array = eqx.field(default=1000.0, converter=_array)
    itae_scale: jax.Array = eqx.field(default=1e-4, converter=_array)
    chattering_scale: jax.Array = eqx.field(default=0.01, converter=_array)

    def __check_init__(self):
        for name in self.__dataclass_fields__:
            v = concrete(getattr(self, name))
            if v is None:
                continue
            if not (np.all(np.isfinite(v)) and np.all(v >= 0)):
                raise ValueError(f"Weights: {name} must be >= 0, got {float(v):g}")
        for name in ("itae_scale", "chattering_scale"):
            v = concrete(getattr(self, name))
            if v is not None and np.any(v <= 0):
                raise ValueError(f"Weights: {name} must be > 0, got {float(v):g}")

    def host(self) -> dict[str, float]:
        return {n: float(np.asarray(getattr(self, n))) for n in self.__dataclass_fields__}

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


# the shape terms: (term name, weight field, quantity)
SHAPE_TERMS = (
    ("overshoot", "overshoot", Quantity.OVERSHOOT),
    ("undershoot", "undershoot", Quantity.UNDERSHOOT),
    ("peak_deviation", "peak_deviation", Quantity.PEAK_DEVIATION),
    ("steady_state_error", "steady_state_error", Quantity.STEADY_STATE_ERROR),
    ("settling_time", "settling", Quantity.SETTLING_TIME),
    ("recovery_time", "recovery", Quantity.RECOVERY_TIME),
)


def term_scale_text(term: str, ref: LimitRef | None, weights: dict) -> str:
    """What one unit of a term of J is (before its weight), for tables and prompts."""
    from .verdict import format_value

    if ref is not None:
        v = ref.limit.host_value
        return f"of its limit {format_value(v, ref.info.unit, ref.info.fraction)}"
    shape = {t: q for t, _, q in SHAPE_TERMS}
    if term in shape:
        scale = DEFAULT_SCALES[shape[term]]
        return "of " + (
            f"{100 * scale:g} % of the reference" if isinstance(scale, float) else scale
        )
    return {
        "itae": f"ITAE over {weights.get('itae_scale', 1e-4):g} s^2",
        "chattering": f"mean input step per period over {weights.get('chattering_scale', 0.01):g}",
        "saturation": "fraction of the time saturated",
        "penalty": "summed relative violation of the limits",
        "divergence": "1 when the run diverged",
    }.get(term, "")


class Aggregate(enum.StrEnum):
    """How per-member J combine over an uncertainty batch."""

    MEAN = "mean"
    WORST = "worst"


class Objective(eqx.Module):
    """Spec + weights -> J; ``aggregate`` is ``"mean"`` or ``"worst"`` over a batch."""

    spec: Spec
    weights: Weights
    aggregate: Aggregate = eqx.field(static=True, default=Aggregate.MEAN)

    def __init__(self, spec: Spec | None = None, weights: Weights | None = None, aggregate="mean"):
        self.spec = spec if spec is not None else Spec()
        self.weights = weights if weights is not None else Weights()
        try:
            self.aggregate = Aggregate(aggregate)
        except ValueError:
            raise ValueError(
                f"Objective: aggregate must be 'mean' or 'worst', got {aggregate!r}"
            ) from None

    def terms(self, m: Metrics, figures=None) -> dict:
        """The weighted terms of J for one run (jittable); ``figures`` from
        :func:`gencontrol_jax.analysis.loop_figures` when the spec needs them."""
        s, w = self.spec, self.weights
        out = {}
        limits = s.applicable(m)
        durations = jnp.asarray(m.durations)
        long = 10.0 * float(max(m.durations))  # an unsettled segment, for the J terms
        for term, weight, q in SHAPE_TERMS:
            mine = [r for r in limits if r.quantity is q]
            wq = getattr(w, weight)
            if mine:
                for r in mine:
                    value = s.measure(r, m, figures, unsettled=long)
                    out[term if len(mine) == 1 else r.key] = wq * value / r.limit.value
                continue
            info = QUANTITIES[q]
            if info.banded:
                mask = m.mask(info.scope)
                if mask.any():
                    ts = m.settling_time[..., 0] / (0.05 * durations)
                    out[term] = wq * jnp.sum(jnp.where(mask, ts, 0.0), -1) / mask.sum()
                else:
                    out[term] = jnp.zeros(jnp.shape(m.itae))
                continue
            values = {
                Quantity.OVERSHOOT: m.overshoot,
                Quantity.UNDERSHOOT: m.undershoot,
                Quantity.PEAK_DEVIATION: m.peak_deviation,
                Quantity.STEADY_STATE_ERROR: m.steady_state_error,
            }[q]
            scale = DEFAULT_SCALES[q]
            if q in (Quantity.UNDERSHOOT, Quantity.PEAK_DEVIATION) and s.overshoot:
                scale = s.overshoot[0].value  # excursions scaled like the overshoot limit
            out[term] = wq * m.worst_segment(values, info.scope) / scale
        out["itae"] = w.itae * m.itae / w.itae_scale
        out["chattering"] = w.chattering * m.duty_variation / m.n_periods / w.chattering_scale
        out["saturation"] = w.saturation * m.saturation_time / m.t_end
        unstable = 0.0
        if figures is not None:
            # a linearly unstable loop: margins mean nothing; penalise by how unstable
            unstable = jnp.minimum(
                10.0, 1.0 + 100.0 * jnp.maximum(0.0, figures.spectral_radius - 1.0)
            ) * (figures.spectral_radius >= 1.0)
        violation = unstable
        long_value = 10.0 * m.t_end
        for r in limits:
            v = s.measure(r, m, figures, unsettled=long_value)
            lim = r.limit.value
            gap = (v - lim) if r.info.upper else (lim - v)
            rel = jnp.maximum(0.0, gap / jnp.abs(lim))
            violation = violation + jnp.where(jnp.isnan(rel), 100.0, jnp.minimum(rel, 100.0))
        out["penalty"] = w.penalty * violation
        out["divergence"] = w.divergence * m.diverged.astype(jnp.result_type(float))
        return out

    def cost(self, m: Metrics, figures=None):
        """J for one run, always finite (non-finite -> ``2 * weights.divergence + 1``)."""
        return self.cost_and_terms(m, figures)[0]

    def cost_and_terms(self, m: Metrics, figures=None) -> tuple:
        """``(J, terms)``: :meth:`cost` and the :meth:`terms` it sums, from one trace."""
        terms = self.terms(m, figures)
        j = sum(terms.values())
        return jnp.where(jnp.isfinite(j), j, 2.0 * self.weights.divergence + 1.0), terms

    def combine(self, costs):
        """Aggregate per-scenario J over the batch axis (last axis)."""
        if self.aggregate is Aggregate.MEAN:
            return jnp.mean(costs, axis=-1)
        return jnp.max(costs, axis=-1)
