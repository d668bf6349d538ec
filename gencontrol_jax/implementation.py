"""Implementation effects of the control loop: what a digital controller really sees and
applies.

Between the plant's sampled measurements and the controller, each measurement named in
:class:`Implementation` goes through its :class:`Sensor` chain, in the order of the
hardware: additive white noise (``noise_rms``, the measurement's unit), an optional
first-order analog filter (time constant ``filter_tau``), then the ADC: clipped to its
``full_scale`` range ``[lo, hi]`` and rounded to the nearest of its ``2**bits`` levels
``lo + j (hi - lo) / (2**bits - 1)``. Between the controller and the plant the applied
input, after saturation to the plant's input bounds, is rounded to the PWM counter's
``2**pwm_bits`` levels over those bounds. The one-period computation delay stays the
problem's ``delay``.

Noise is seeded: the problem folds its batch-member index into ``key`` and the rollout
folds in the control-period index, so one member's noise is the same for every particle
of a swarm (PSO compares particles on common random numbers) and differs between
members. ``None`` (no implementation) is the ideal loop, bit for bit today's.

Example::

    impl = Implementation.build(
        plant,
        {"v_out": Sensor(bits=12, full_scale=(0.0, 150.0), noise_rms=0.3)},
        pwm_bits=10,
        seed=0,
    )
    problem = Problem.build(plant, scenario, implementation=impl)
"""

from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .plants import AbstractPlant


def quantise(v, lo, hi, bits: int):
    """``v`` clipped to ``[lo, hi]`` and rounded to the nearest of ``2**bits`` levels."""
    step = (hi - lo) / (2.0**bits - 1.0)
    return lo + jnp.round((jnp.clip(v, lo, hi) - lo) / step) * step


class Sensor(eqx.Module):
    """One measurement's sensor chain: noise, analog filter, ADC (each optional).

    - ``bits``: ADC resolution (``None``: no ADC, the value is exact);
    - ``full_scale``: the ADC's input range ``(lo, hi)`` in the measurement's unit
      (needed with ``bits``); a value outside it reads as the nearest end;
    - ``noise_rms``: RMS of the additive white noise, the measurement's unit (0: none);
    - ``filter_tau``: time constant (s) of a first-order low-pass before the ADC
      (``None``: none).
    """

    bits: int | None = eqx.field(static=True, default=None)
    full_scale: tuple[jax.Array, jax.Array] | None = None
    noise_rms: jax.Array | None = None
    filter_tau: jax.Array | None = None

    def __check_init__(self):
        if self.bits is not None:
            if not (isinstance(self.bits, int) and 1 <= self.bits <= 32):
                raise ValueError(f"Sensor: bits must be an integer in [1, 32], got {self.bits!r}")
            if self.full_scale is None:
                raise ValueError("Sensor: an ADC (bits) needs full_scale = (lo, hi)")
        if self.full_scale is not None and _concrete(self.full_scale):
            lo, hi = (float(np.asarray(v)) for v in self.full_scale)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"Sensor: full_scale must be (lo, hi) with lo < hi, got {lo, hi}")
        if self.noise_rms is not None and _concrete(self.noise_rms):
            if not (np.isfinite(float(self.noise_rms)) and float(self.noise_rms) >= 0):
                raise ValueError(f"Sensor: noise_rms must be >= 0, got {float(self.noise_rms)}")
        if self.filter_tau is not None and _concrete(self.filter_tau):
            if not (np.isfinite(float(self.filter_tau)) and float(self.filter_tau) > 0):
                raise ValueError(f"Sensor: filter_tau must be > 0 s, got {float(self.filter_tau)}")

    @property
    def filtered(self) -> bool:
        return self.filter_tau is not None

    def describe(self) -> str:
        parts = []
        if self.bits is not None:
            lo, hi = (float(np.asarray(v)) for v in self.full_scale)
            parts.append(f"{self.bits}-bit ADC over [{lo:g}, {hi:g}]")
        if self.noise_rms is not None and float(self.noise_rms) > 0:
            parts.append(f"{float(self.noise_rms):.3g} RMS noise")
        if self.filter_tau is not None:
            parts.append(f"filter tau {float(self.filter_tau):.3g} s")
        return ", ".join(parts) or "ideal"


def _of_full_scale(s: Sensor) -> str:
    if s.full_scale is None:
        return ""
    span = float(np.asarray(s.full_scale[1])) - float(np.asarray(s.full_scale[0]))
    return f" ({100 * float(s.noise_rms) / span:.3g} % FS)"


def _concrete(tree) -> bool:
    return not any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves(tree))


def _f(v):
    return None if v is None else jnp.asarray(v, jnp.result_type(float))


class Implementation(eqx.Module):
    """The sensor chains (by measurement name), the PWM resolution and the noise key.

    Build it with :meth:`build`, which checks the names against the plant and finds the
    measurement the controlled output ``y`` is read from (its sensor is ``y``'s too).
    ``key`` is raw key data (``jax.random.key_data``), so the module pickles.
    """

    sensors: dict[str, Sensor]
    pwm_bits: int | None = eqx.field(static=True)
    key: jax.Array
    output_source: str | None = eqx.field(static=True, default=None)

    @classmethod
    def build(
        cls,
        plant: AbstractPlant,
        sensors: Mapping[str, Sensor] | None = None,
        *,
        pwm_bits: int | None = None,
        seed: int = 0,
    ) -> "Implementation":
        """Check the sensors against ``plant``'s measurements and its input bounds."""
        names = measurement_names(plant)
        sensors = dict(sensors or {})
        for name in sensors:
            if name not in names:
                raise ValueError(
                    f"Implementation: {type(plant).__name__} has no measurement {name!r}; "
                    f"its measurements are {list(names)}"
                )
        if pwm_bits is not None:
            if not (isinstance(pwm_bits, int) and not isinstance(pwm_bits, bool)):
                raise ValueError(f"Implementation: pwm_bits must be an integer, got {pwm_bits!r}")
            if not 1 <= pwm_bits <= 32:
                raise ValueError(f"Implementation: pwm_bits must be in [1, 32], got {pwm_bits}")
            lo, hi = (float(np.asarray(b)) for b in plant.input_bounds())
            if not (np.isfinite(lo) and np.isfinite(hi)):
                raise ValueError(
                    "Implementation: pwm_bits needs finite input bounds; "
                    f"{type(plant).__name__} has [{lo:g}, {hi:g}]"
                )
        sensors = {
            n: Sensor(
                bits=s.bits,
                full_scale=None if s.full_scale is None else tuple(_f(v) for v in s.full_scale),
                noise_rms=_f(s.noise_rms),
                filter_tau=_f(s.filter_tau),
            )
            for n, s in sensors.items()
        }
        return cls(
            sensors=sensors,
            pwm_bits=pwm_bits,
            key=jax.random.key_data(jax.random.key(int(seed))),
            output_source=_output_source(plant),
        )

    def describe(self) -> str:
        """``"12-bit ADC on v_out, i_L, v_in; RMS noise v_out 0.3 (0.2 % FS); 10-bit PWM"``
        (noise in the measurement's unit, and as a share of the full-scale span)."""
        parts = []
        by_bits: dict[int, list[str]] = {}
        for n, s in self.sensors.items():
            if s.bits is not None:
                by_bits.setdefault(s.bits, []).append(n)
        parts += [f"{b}-bit ADC on {', '.join(ns)}" for b, ns in by_bits.items()]
        noisy = [
            f"{n} {float(s.noise_rms):.3g}" + _of_full_scale(s)
            for n, s in self.sensors.items()
            if s.noise_rms is not None and float(s.noise_rms) > 0
        ]
        if noisy:
            parts.append("RMS noise " + ", ".join(noisy))
        filt = [f"{n} {float(s.filter_tau):.3g} s" for n, s in self.sensors.items() if s.filtered]
        if filt:
            parts.append("filter tau " + ", ".join(filt))
        if self.pwm_bits is not None:
            parts.append(f"{self.pwm_bits}-bit PWM")
        return "; ".join(parts) or "no effects"

    def for_member(self, index) -> "Implementation":
        """The implementation of batch member ``index`` (its own noise key)."""
        data = jax.random.key_data(jax.random.fold_in(jax.random.wrap_key_data(self.key), index))
        return eqx.tree_at(lambda i: i.key, self, data)

    # --- in the loop ---------------------------------------------------------------

    def init_state(self, meas: dict) -> dict:
        """The filters' state at t = 0: settled on the noise-free first sample
        (``{name: (filter output, last filter input)}``)."""
        return {n: (meas[n], meas[n]) for n, s in self.sensors.items() if s.filtered}

    def sense(self, meas: dict, state: dict, k, dt: float):
        """What the controller sees in period ``k``: ``(sensed measurements, state)``.

        A filter integrates exactly the input interpolated linearly between the last
        sample and this one (first-order hold), so a constant input gives the analytic
        response ``1 - exp(-t / tau)`` at every sample.
        """
        f = jnp.result_type(float)
        noisy = [n for n, s in self.sensors.items() if s.noise_rms is not None]
        if noisy:
            key = jax.random.fold_in(jax.random.wrap_key_data(self.key), k)
            draws = jax.random.normal(key, (len(noisy),), f)
        out, new_state = dict(meas), {}
        for n, s in self.sensors.items():
            v = jnp.asarray(meas[n], f)
            if s.noise_rms is not None:
                v = v + s.noise_rms * draws[noisy.index(n)]
            if s.filtered:
                y_prev, v_prev = state[n]
                e = jnp.exp(-dt / s.filter_tau)
                slope = 1.0 - (s.filter_tau / dt) * (1.0 - e)
                y = e * y_prev + (1.0 - e) * v_prev + slope * (v - v_prev)
                new_state[n] = (y, v)
                v = y
            if s.bits is not None:
                v = quantise(v, s.full_scale[0], s.full_scale[1], s.bits)
            out[n] = v
        if self.output_source in self.sensors:
            out["y"] = out[self.output_source]
        return out, new_state

    def apply(self, u, lo, hi):
        """The input the PWM applies for a (saturated) input ``u``."""
        if self.pwm_bits is None:
            return u
        return quantise(u, lo, hi, self.pwm_bits)


def measurement_names(plant: AbstractPlant) -> tuple[str, ...]:
    """The names a sensor can be keyed by: the plant's measurements (``y`` alone for a
    plant that measures nothing else)."""
    meas = _probe(plant, 0)
    names = tuple(k for k in meas if k != "y")
    return names or ("y",)


def _probe(plant, seed: int) -> dict:
    n = len(plant.state_names)
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.uniform(0.5, 2.0, n), jnp.result_type(float))
    w = {
        k: jnp.asarray(rng.uniform(0.5, 2.0), jnp.result_type(float)) for k in plant.exogenous_names
    }
    return {k: np.asarray(v) for k, v in plant.measure(x, w).items()}


def _output_source(plant) -> str | None:
    """The measurement the controlled output ``y`` equals (``v_out`` for a converter),
    found by sampling the measurement at two random states; ``"y"`` if none does."""
    a, b = _probe(plant, 1), _probe(plant, 2)
    for k in a:
        if k != "y" and np.array_equal(a[k], a["y"]) and np.array_equal(b[k], b["y"]):
            return k
    return "y"


__all__ = ["Implementation", "Sensor", "measurement_names", "quantise"]
