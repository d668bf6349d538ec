"""Reference-tracking problems on transfer-function plants, and a generator of test plants.

:func:`tracking_scenario` and :func:`scale_free_weights` size a unit-step scenario and
its weights to a :class:`~gencontrol_jax.plants.TransferFunctionPlant` and a spec
(:func:`gencontrol_jax.cases.tracking_case` puts them together). :func:`generate_cases`
draws the plant families of the ``benchmarks/tf_zoo.py`` benchmark (first-, second- and
higher-order; stable, unstable, with delay) with random phase-margin and settling-time
specs, seeded.
"""

from dataclasses import dataclass

import numpy as np

from .objective import Spec, Weights
from .plants import TransferFunctionPlant
from .scenario import step_scenario


def open_loop_settling_time(plant: TransferFunctionPlant, band: float = 0.02) -> float:
    """2 % settling time of the plant's own unit-step response (stable plants), in s.

    Unstable poles are mirrored into the left half-plane first, so an unstable plant
    gets the time scale of its stable mirror image. Computed in float64 with scipy.
    """
    from scipy import signal

    poles = plant.poles()
    den = np.real(np.poly(np.where(poles.real > 0, -poles.conj(), poles)))
    den = den * plant.den[0] / den[0]
    sys = signal.lti(plant.num, den)
    slow = min(abs(p.real) for p in np.roots(den) if abs(p.real) > 1e-12)
    t = np.linspace(0.0, 12.0 / slow, 20000)
    _, y = signal.step(sys, T=t)
    final = y[-1]
    out = np.flatnonzero(np.abs(y - final) > band * abs(final))
    ts = t[out[-1] + 1] if out.size and out[-1] + 1 < t.size else 0.0
    return float(ts + plant.delay)


def tracking_scenario(
    plant: TransferFunctionPlant,
    *,
    settling_time: float | None = None,
    t_end: float | None = None,
    control_period: float | None = None,
    max_periods: int = 2000,
    reference: float = 1.0,
    disturbance=0.0,
):
    """A reference step on ``plant`` sized to the spec.

    ``t_end`` defaults to three times ``settling_time`` (the spec's limit; without one,
    :func:`step_scenario`'s default); the control period is the plant's suggested
    period, lengthened if needed so the run has at most ``max_periods`` periods (and
    kept a whole fraction of the delay).
    """
    if t_end is None and settling_time is not None:
        t_end = 3.0 * settling_time
    dt = control_period
    if dt is None:
        dt = plant.suggested_period()
        if t_end is not None and t_end / dt > max_periods:
            dt = t_end / max_periods
            if plant.delay > 0:
                dt = plant.delay / max(1, np.floor(plant.delay / dt))
    return step_scenario(
        plant, t_end=t_end, control_period=dt, reference=reference, disturbance=disturbance
    )


def scale_free_weights(plant, scenario, *, input_floor: float = 0.0, **overrides) -> Weights:
    """:meth:`Weights.for_tracking` with the input scale taken from the plant.

    The scale is the steady input ``|reference| * input_per_output`` (from the plant's
    ``design_values``), at least ``input_floor`` times the input range: a drive's
    no-load input can be nearly zero (a PMSM's friction current), which would make
    every input change read as chattering.
    """
    ref = float(np.max(np.abs(np.asarray(scenario.reference.values))))
    lo, hi = plant.input_bounds()
    steady = ref * plant.design_values()["input_per_output"]
    return Weights.for_tracking(scenario, max(steady, input_floor * (hi - lo)), **overrides)


# --- the generated plant families ---------------------------------------------------------

CATEGORIES = ("first_order", "second_order", "higher_order")


@dataclass(frozen=True)
class GeneratedCase:
    category: str
    kind: str  # stable | unstable | delay
    plant: TransferFunctionPlant
    spec: Spec
    open_loop_settling: float

    def describe(self) -> str:
        pm, ts = self.spec.value("phase_margin"), self.spec.value("settling_time")
        return (
            f"{self.category}/{self.kind}: {self.plant.describe()}; spec PM > "
            f"{pm:.0f} deg, Ts < {ts:.3g} s"
        )


def _plant(category: str, kind: str, rng: np.random.Generator) -> TransferFunctionPlant:
    k = float(rng.uniform(0.5, 5.0) * rng.choice([1.0, -1.0], p=[0.8, 0.2]))
    tau = float(10 ** rng.uniform(-1.0, 1.0))  # 0.1 .. 10 s
    delay = float(rng.uniform(0.1, 0.5) * tau) if kind == "delay" else 0.0
    if category == "first_order":
        den = [tau, -1.0] if kind == "unstable" else [tau, 1.0]
        if kind == "unstable":
            delay = float(rng.uniform(0.0, 0.1) * tau)
        return TransferFunctionPlant(num=[k], den=den, delay=delay)
    if category == "second_order":
        if kind == "unstable":
            r = float(rng.uniform(2.0, 5.0))  # stable pole r times faster than the unstable
            den = np.polymul([tau, -1.0], [tau / r, 1.0])
            return TransferFunctionPlant(num=[k], den=den)
        if rng.uniform() < 0.5:  # underdamped
            zeta = float(rng.uniform(0.2, 1.0))
            w = 1.0 / tau
            return TransferFunctionPlant(
                num=[k * w * w], den=[1.0, 2 * zeta * w, w * w], delay=delay
            )
        r = float(rng.uniform(1.5, 5.0))
        num = [k]
        if rng.uniform() < 0.5:  # a left-half-plane zero
            zt = float(rng.uniform(0.3, 3.0) * tau)
            num = [k * zt, k]
        return TransferFunctionPlant(
            num=num, den=np.polymul([tau, 1.0], [tau / r, 1.0]), delay=delay
        )
    # higher order: orders 3 to 6
    order = int(rng.integers(3, 7))
    if kind == "unstable":  # one unstable pole, fast stable lags (actuator, sensor)
        order = int(rng.integers(3, 5))
        stable = [tau / float(rng.uniform(10.0, 20.0)) for _ in range(order - 1)]
        den = np.array([tau, -1.0])
        for t in stable:
            den = np.polymul(den, [t, 1.0])
        return TransferFunctionPlant(num=[k], den=den)
    spread = float(rng.uniform(1.0, 2.0))
    taus = tau * spread ** -np.arange(order) / order
    den = np.array([1.0])
    for t in taus:
        den = np.polymul(den, [t, 1.0])
    num = np.array([k])
    if kind == "stable" and rng.uniform() < 0.3:  # proper: fast zeros, num order = den order
        c = float(rng.uniform(0.05, 0.2))
        for t in taus:
            num = np.polymul(num, [c * t, 1.0])
    return TransferFunctionPlant(num=num, den=den, delay=delay if kind == "delay" else 0.0)


def generate_cases(n_per_category: int = 10, seed: int = 0) -> list[GeneratedCase]:
    """``n_per_category`` plants in each of :data:`CATEGORIES`, cycling stable /
    unstable / with-delay, with random specs:

    - phase margin at least ``U(30, 60)`` degrees;
    - 2 % settling time at most ``U(0.8, 1.6)`` times the plant's open-loop settling
      time (of its stable mirror image for an unstable plant: ``U(1.0, 2.0)``);
    - overshoot below 25 %, steady-state error below 2 %.
    """
    rng = np.random.default_rng(seed)
    kinds = ("stable", "unstable", "delay")
    out = []
    for category in CATEGORIES:
        for i in range(n_per_category):
            kind = kinds[i % 3]
            plant = _plant(category, kind, rng)
            ts_ol = open_loop_settling_time(plant)
            factor = rng.uniform(1.0, 2.0) if kind == "unstable" else rng.uniform(0.8, 1.6)
            spec = Spec(
                overshoot=0.25,
                steady_state_error=0.02,
                phase_margin=float(np.round(rng.uniform(30.0, 60.0), 1)),
                settling_time=float(factor * ts_ol),
            )
            out.append(GeneratedCase(category, kind, plant, spec, ts_ol))
    return out
