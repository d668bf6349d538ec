"""Test scenarios: time grid, reference and exogenous schedules, uncertainty batches.

A :class:`Scenario` is an ``eqx.Module`` whose *timing* (control period, number of
periods, the control periods at which schedules change) is static and whose
*values* are arrays, so a batch of scenarios (uncertainty corners, Monte Carlo
draws) is the same type with a leading axis on every array and can be ``vmap``-ed.
Schedules are piecewise constant and change only at control-period boundaries.
"""

import dataclasses
import enum
import itertools
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .metrics import SegmentKind
from .plants import AbstractConverter, AbstractPlant

ScheduleLike = float | Sequence[tuple[float, float]]


class Schedule(eqx.Module):
    """A piecewise-constant signal: ``values[i]`` holds from period ``steps[i]`` on.

    ``steps`` (static) are control-period indices, ``steps[0] == 0``.
    """

    steps: tuple[int, ...] = eqx.field(static=True)
    values: jax.Array

    def at(self, k) -> jax.Array:
        """The value during control period ``k`` (an integer, traced or not)."""
        v = self.values[..., 0]
        for i, s in enumerate(self.steps[1:], start=1):
            v = jnp.where(k >= s, self.values[..., i], v)
        return v


def _schedule(name: str, spec: ScheduleLike, dt: float, n: int) -> Schedule:
    if isinstance(spec, Schedule):
        return spec
    if np.ndim(spec) == 0:
        pairs = [(0.0, float(spec))]
    else:
        pairs = [(float(t), float(v)) for t, v in spec]
    times = [t for t, _ in pairs]
    if times[0] != 0.0:
        raise ValueError(f"Scenario: schedule '{name}' must start at t = 0 s, got {times[0]:g} s")
    if any(b <= a for a, b in itertools.pairwise(times)):
        raise ValueError(f"Scenario: schedule '{name}' times must increase, got {times}")
    steps = [round(t / dt) for t in times]
    for t, s in zip(times, steps):
        if abs(s * dt - t) > 1e-6 * max(dt, abs(t)):
            raise ValueError(
                f"Scenario: schedule '{name}' changes at t = {t:g} s, which is not a "
                f"multiple of the control period {dt:g} s"
            )
        if s >= n:
            raise ValueError(
                f"Scenario: schedule '{name}' changes at t = {t:g} s, at or after the end "
                f"t_end = {n * dt:g} s"
            )
    vals = np.array([v for _, v in pairs])
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"Scenario: schedule '{name}' has non-finite values {vals}")
    return Schedule(steps=tuple(steps), values=jnp.asarray(vals, dtype=jnp.result_type(float)))


class InitialCondition(enum.StrEnum):
    """Where a run starts: the plant's rest state under the signals at t = 0 (a boost
    charged to V_in through its diode), its steady state at the first reference and
    signals (computed by :meth:`AbstractPlant.equilibrium` for each batch member), or a
    given state."""

    REST = "rest"
    STEADY_STATE = "steady_state"
    GIVEN = "given"


class Scenario(eqx.Module):
    """One closed-loop test: timing, reference, exogenous signals, initial state.

    **Arguments** (of :meth:`build`):

    - ``t_end``: simulated time (s).
    - ``control_period``: sampling / switching period (s); the controller runs once
      per period and its output is held (ZOH).
    - ``reference``: the setpoint, a number or ``[(t, value), ...]``.
    - ``exogenous``: one schedule per name in the plant's ``exogenous_names``.
    - ``initial_state``: plant state at t = 0; ``None`` or ``"rest"`` for the plant's
      rest state under the signals at t = 0 (for a boost: charged to ``V_in`` through
      the diode); ``"steady_state"`` for the plant's steady state at the first reference
      and signals (each batch member its own, see :class:`InitialCondition`).
    """

    control_period: float = eqx.field(static=True)
    n_periods: int = eqx.field(static=True)
    reference: Schedule
    exogenous: dict[str, Schedule]
    initial_state: jax.Array | None
    initial: InitialCondition = eqx.field(static=True, default=InitialCondition.REST)

    @classmethod
    def build(
        cls,
        *,
        t_end: float,
        control_period: float,
        reference: ScheduleLike,
        exogenous: Mapping[str, ScheduleLike],
        initial_state=None,
    ) -> "Scenario":
        if not (np.isfinite(control_period) and control_period > 0):
            raise ValueError(f"Scenario: control_period must be > 0 s, got {control_period}")
        if not (np.isfinite(t_end) and t_end >= 10 * control_period):
            raise ValueError(
                f"Scenario: t_end must be at least 10 control periods "
                f"({10 * control_period:g} s), got {t_end}"
            )
        n = round(t_end / control_period)
        ref = _schedule("reference", reference, control_period, n)
        exo = {k: _schedule(k, v, control_period, n) for k, v in exogenous.items()}
        if initial_state is None or isinstance(initial_state, str):
            try:
                initial = InitialCondition(initial_state or "rest")
            except ValueError:
                raise ValueError(
                    "Scenario: initial_state must be 'rest', 'steady_state' or a state "
                    f"vector, got {initial_state!r}"
                ) from None
            if initial is InitialCondition.GIVEN:
                raise ValueError("Scenario: initial_state 'given' needs the state vector")
            x0 = None
        else:
            initial = InitialCondition.GIVEN
            x0 = jnp.asarray(initial_state, dtype=jnp.result_type(float))
            if x0.ndim != 1 or not bool(jnp.all(jnp.isfinite(x0))):
                raise ValueError(
                    f"Scenario: initial_state must be a finite state vector, got {initial_state}"
                )
        return cls(
            control_period=float(control_period),
            n_periods=int(n),
            reference=ref,
            exogenous=exo,
            initial_state=x0,
            initial=initial,
        )

    def resolved(self, plant: AbstractPlant) -> "Scenario":
        """With a steady-state start, the scenario with ``plant``'s own steady state as
        its initial state (computed now, once); otherwise unchanged."""
        if self.initial is not InitialCondition.STEADY_STATE:
            return self
        r0, w0 = self.signals(0)
        x0, _ = plant.equilibrium(r0, w0, self.control_period)
        return dataclasses.replace(self, initial_state=jnp.asarray(x0))

    @property
    def t_end(self) -> float:
        return self.n_periods * self.control_period

    @property
    def segment_starts(self) -> tuple[int, ...]:
        """Control periods at which any schedule changes (0 first): the metric segments."""
        steps = set(self.reference.steps)
        for s in self.exogenous.values():
            steps.update(s.steps)
        return tuple(sorted(steps))

    @property
    def reference_steps(self) -> tuple[bool, ...]:
        """For each segment: does the reference (or start-up) change at its start?"""
        return tuple(k.reference_change for k in self.segment_kinds)

    @property
    def segment_kinds(self) -> tuple[SegmentKind, ...]:
        """The kind of each metric segment: the start-up, then a reference step where
        the reference schedule changes, a disturbance where only other signals do."""
        ref = set(self.reference.steps)
        return tuple(
            SegmentKind.STARTUP
            if s == 0
            else SegmentKind.REFERENCE_STEP
            if s in ref
            else SegmentKind.DISTURBANCE
            for s in self.segment_starts
        )

    def signals(self, k) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Reference and exogenous signals during control period ``k``."""
        return self.reference.at(k), {n: s.at(k) for n, s in self.exogenous.items()}

    def check(self, plant: AbstractPlant) -> None:
        """Raise a clear ``ValueError`` if this scenario does not fit ``plant``."""
        missing = set(plant.exogenous_names) - set(self.exogenous)
        extra = set(self.exogenous) - set(plant.exogenous_names)
        name = type(plant).__name__
        if missing:
            raise ValueError(f"Scenario: {name} needs exogenous schedules {sorted(missing)}")
        if extra:
            raise ValueError(
                f"Scenario: {name} has no exogenous input {sorted(extra)}; "
                f"it takes {list(plant.exogenous_names)}"
            )
        if self.initial_state is not None and self.initial_state.shape[-1] != len(
            plant.state_names
        ):
            raise ValueError(
                f"Scenario: initial_state has {self.initial_state.shape[-1]} entries, "
                f"{name} has {len(plant.state_names)} states {plant.state_names}"
            )
        for k in self.segment_starts:
            ref, w = self.signals(k)
            plant.check_operating_point(ref, w)


def step_scenario(
    plant,
    *,
    t_end: float | None = None,
    control_period: float | None = None,
    reference: float = 1.0,
    disturbance: ScheduleLike = 0.0,
):
    """A reference step for a transfer-function plant, from rest at t = 0.

    ``control_period`` defaults to the plant's :meth:`suggested_period` (from its
    fastest pole or zero, a whole fraction of the delay); ``t_end`` to 20 time
    constants of the slowest nonzero pole or zero plus 10 delays, rounded to whole
    periods. ``disturbance`` is an input-disturbance schedule (``[(t, d), ...]``).
    """
    dt = float(control_period) if control_period is not None else plant.suggested_period()
    if t_end is None:
        mags = [abs(p) for p in (*plant.poles(), *plant.zeros()) if abs(p) > 1e-12]
        slow = min(mags) if mags else plant.characteristic_frequency()
        t_end = 20.0 / slow + 10.0 * plant.delay
    n = max(10, round(t_end / dt))
    scenario = Scenario.build(
        t_end=n * dt,
        control_period=dt,
        reference=reference,
        exogenous={"input_disturbance": disturbance},
    )
    scenario.check(plant)
    return scenario


# --- batches -------------------------------------------------------------------------


def stack(items: Sequence):
    """Stack equally-structured pytrees (plants, scenarios) along a new leading axis."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *items)


def _scaled(plant: AbstractPlant, scenario: Scenario, factors: Mapping[str, float]):
    for name, f in factors.items():
        if name in scenario.exogenous:
            scenario = eqx.tree_at(
                lambda s, n=name: s.exogenous[n].values,
                scenario,
                scenario.exogenous[name].values * f,
            )
        else:
            plant = eqx.tree_at(lambda p, n=name: getattr(p, n), plant, getattr(plant, name) * f)
    return plant, scenario


def nominal_of(plant: AbstractPlant, scenario: Scenario, name: str) -> float:
    if name in scenario.exogenous:
        return float(np.asarray(scenario.exogenous[name].values)[..., 0])
    return float(np.asarray(getattr(plant, name)))


def factor_bounds(
    plant: AbstractPlant, scenario: Scenario, ranges: Mapping[str, float | Sequence[float]]
) -> dict[str, tuple[float, float]]:
    """``{name: (low factor, high factor)}`` relative to the nominal value, from
    :func:`uncertainty_batch`'s ``ranges`` (validated; errors name the entry)."""
    bounds = {}  # name -> (low factor, high factor)
    for n in ranges:
        if n not in scenario.exogenous and not isinstance(getattr(plant, n, None), jax.Array):
            raise ValueError(
                f"uncertainty_batch: '{n}' is neither a parameter of {type(plant).__name__} "
                f"nor an exogenous schedule {sorted(scenario.exogenous)}"
            )
        r = ranges[n]
        if isinstance(r, int | float | np.floating) and not isinstance(r, bool):
            if not 0 <= r < 1:
                raise ValueError(
                    f"uncertainty_batch: relative range of '{n}' must be in [0, 1), got {r}"
                )
            bounds[n] = (1.0 - float(r), 1.0 + float(r))
            continue
        try:
            lo, hi = (float(v) for v in r)
        except (TypeError, ValueError):
            raise ValueError(
                f"uncertainty_batch: range of '{n}' must be a relative half-range (0.2) or "
                f"[low, high], got {r!r}"
            ) from None
        v0 = nominal_of(plant, scenario, n)
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"uncertainty_batch: range of '{n}' needs low < high, got {r!r}")
        if v0 == 0:
            raise ValueError(
                f"uncertainty_batch: '{n}' is 0 at nominal; give it an absolute range only "
                "where the nominal value is nonzero"
            )
        bounds[n] = tuple(sorted((lo / v0, hi / v0)))
    return bounds


def members_of(plant: AbstractPlant, scenario: Scenario, factors: Sequence[Mapping[str, float]]):
    """``(plant, scenario)`` pairs scaled by each factor set (checked; a steady-state start
    resolved per member)."""
    pairs = []
    for f in factors:
        p, s = _scaled(plant, scenario, f)
        s.check(p)
        if s.initial is InitialCondition.STEADY_STATE:
            s = dataclasses.replace(s, initial_state=None).resolved(p)
        pairs.append((p, s))
    return pairs


def scaled_batch(
    plant: AbstractPlant, scenario: Scenario, factors: Mapping[str, np.ndarray]
) -> tuple[AbstractPlant, Scenario]:
    """The stacked batch of ``plant`` and ``scenario`` scaled by ``factors`` (``{name:
    array of one factor per member}``), built with array operations: what
    :func:`members_of` and :func:`stack` give, without a Python loop over members.
    The members are not checked one by one (check the range's corners with
    :func:`members_of`); a scenario that starts at the steady state needs
    :func:`members_of` (each member's own equilibrium)."""
    if scenario.initial is InitialCondition.STEADY_STATE and scenario.initial_state is None:
        raise ValueError("scaled_batch: a steady-state start needs members_of (per member)")
    n = len(next(iter(factors.values())))

    def tile(a):
        return jnp.broadcast_to(a, (n, *jnp.shape(a)))

    plants, scenarios = jax.tree.map(tile, (plant, scenario))
    for name, f in factors.items():
        f = jnp.asarray(f, jnp.result_type(float))
        if name in scenario.exogenous:
            vals = scenarios.exogenous[name].values
            scenarios = eqx.tree_at(
                lambda s, n=name: s.exogenous[n].values,
                scenarios,
                vals * f.reshape((n,) + (1,) * (vals.ndim - 1)),
            )
        else:
            plants = eqx.tree_at(lambda p, n=name: getattr(p, n), plants, getattr(plants, name) * f)
    return plants, scenarios


def uncertainty_batch(
    plant: AbstractPlant,
    scenario: Scenario,
    ranges: Mapping[str, float | Sequence[float]],
    *,
    mode: str = "corners",
    n_draws: int = 16,
    key: jax.Array | None = None,
    include_nominal: bool = True,
):
    """A batch of (plant, scenario) pairs under parameter uncertainty.

    ``ranges`` maps a plant parameter (``"inductance"``) or an exogenous schedule
    (``"input_voltage"``, ``"load_resistance"``) to its range: a number ``r`` is a
    relative half-range (the value is scaled by a factor in ``[1 - r, 1 + r]``), a pair
    ``(low, high)`` an absolute range in the parameter's unit (it need not be centred
    on the nominal value: V_in 9-16 V around 12 V). A schedule is scaled as a whole,
    by ``value / (its value at t = 0)``. ``mode="corners"`` takes all ``2^k`` extreme
    combinations; ``mode="monte_carlo"`` draws ``n_draws`` uniform values in the
    ranges with ``key`` (seeded, reproducible). The nominal case comes first when
    ``include_nominal``. A scenario that starts at the steady state
    (``initial_state="steady_state"``) starts each member at *its own* steady state.
    Returns the stacked ``(plants, scenarios)``.

    Example (the paper's batch: L and C +-30 %, V_in 40-60 V)::

        plants, scenarios = uncertainty_batch(
            plant, scenario, {"inductance": 0.3, "capacitance": 0.3, "input_voltage": (40, 60)})
    """
    bounds = factor_bounds(plant, scenario, ranges)
    names = list(bounds)
    if mode == "corners":
        combos = list(itertools.product(*[(0, 1)] * len(names)))
        factors = [{n: bounds[n][c] for n, c in zip(names, combo)} for combo in combos]
    elif mode == "monte_carlo":
        if key is None:
            raise ValueError("uncertainty_batch: mode='monte_carlo' needs a PRNG key")
        u = np.asarray(jax.random.uniform(key, (n_draws, len(names))))
        factors = [
            {n: bounds[n][0] + ui * (bounds[n][1] - bounds[n][0]) for n, ui in zip(names, row)}
            for row in u
        ]
    else:
        raise ValueError(
            f"uncertainty_batch: mode must be 'corners' or 'monte_carlo', got {mode!r}"
        )
    if include_nominal:
        factors = [dict.fromkeys(names, 1.0), *factors]
    pairs = members_of(plant, scenario, factors)
    return stack([p for p, _ in pairs]), stack([s for _, s in pairs])


def nominal_values(plant: AbstractPlant, scenario: Scenario) -> dict[str, float | str]:
    """What a controller designer knows: nominal plant parameters and signals at t = 0.

    For a batch, the first member (the nominal case of :func:`uncertainty_batch`).
    Keys: the plant's scalar array parameters, its input limits (``duty_min``,
    ``duty_max`` and the same as ``input_min``, ``input_max``), the plant's
    :meth:`~AbstractPlant.design_values`, ``reference``, each exogenous signal,
    ``control_period``; for a converter its ``topology`` (a :class:`Topology` value).
    """
    first = jax.tree.map(lambda a: a[0], (plant, scenario)) if batch_size_of(scenario) else None
    if first is not None:
        plant, scenario = first
    out = {}
    for name in type(plant).__dataclass_fields__:
        v = getattr(plant, name)
        if isinstance(v, jax.Array) and v.ndim == 0:
            out[name] = float(v)
    lo, hi = plant.input_bounds()
    out["duty_min"], out["duty_max"] = float(lo), float(hi)
    out["input_min"], out["input_max"] = float(lo), float(hi)
    out.update({k: float(v) for k, v in plant.design_values().items()})
    r0, w0 = scenario.signals(0)
    out["reference"] = float(r0)
    out.update({k: float(v) for k, v in w0.items()})
    if "load_power" in out and "load_resistance" not in out:
        # a constant-power load: the resistance that draws that power at the reference
        # (with the parallel resistance where there is one)
        g = out["load_power"] / out["reference"] ** 2 + 1.0 / out.get("parallel_resistance", np.inf)
        out["load_resistance"] = 1.0 / g
    out["control_period"] = scenario.control_period
    if isinstance(plant, AbstractConverter):  # its templates' feed-forward comes from it
        out["topology"] = plant.topology.value
    return out


def batch_size_of(scenario: Scenario) -> int:
    """Leading batch size of a scenario (0 for a single, unbatched scenario)."""
    vals = scenario.reference.values
    return int(vals.shape[0]) if vals.ndim == 2 else 0


def truncated(scenario: Scenario, n_periods: int) -> Scenario:
    """The first ``n_periods`` of ``scenario`` (schedule changes after that dropped)."""
    n = min(int(n_periods), scenario.n_periods)

    def cut(s: Schedule) -> Schedule:
        keep = [i for i, k in enumerate(s.steps) if k < n]
        return Schedule(steps=tuple(s.steps[i] for i in keep), values=s.values[..., keep])

    return Scenario(
        control_period=scenario.control_period,
        n_periods=n,
        reference=cut(scenario.reference),
        exogenous={k: cut(v) for k, v in scenario.exogenous.items()},
        initial_state=scenario.initial_state,
        initial=scenario.initial,
    )
