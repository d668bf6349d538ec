"""Standard sliding-mode control with a current-type surface (sign switching).

A voltage surface is non-minimum phase on a boost (RHP zero), so the surface is
on the inductor current, with the current reference set from the voltage error:

    i_ref = clip(ref^2 / (R_nom v_in) + kv (v_ref - v_out), 0, i_max)
    s     = i_L - i_ref                                          (A)
    d     = d_eq - K sign(s),   d_eq = 1 - v_in / v_out

``d_eq`` is the equivalent control that holds ds/dt = 0 (L di/dt = v_in - (1-d) v_out);
with d = d_eq - K sign(s), ds/dt = -(v_out/L) K sign(s): a reaching law. Sampled at
the switching frequency the sign term makes the duty chatter by +-K.
"""

import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractBoost,
    AbstractController,
    Bound,
    Structure,
    boost_equivalent_duty,
    gain,
    nominal_value,
)


class SMC(AbstractController):
    kv: jnp.ndarray  # A/V, current reference per volt of error
    K: jnp.ndarray  # switching gain, duty
    r_nom: float = eqx.field(static=True, default=50.0)
    i_max: float = eqx.field(static=True, default=16.0)
    family = AbstractBoost
    structure = Structure.SLIDING_MODE

    def bounds(self):
        return {
            "kv": Bound(1e-2, 10.0, log=True, unit="A/V"),
            "K": Bound(1e-3, 0.5, log=True, unit="duty"),
        }

    @classmethod
    def default(cls, nominal):
        n = "SMC"
        r, vin, vref = (
            nominal_value(nominal, k, n) for k in ("load_resistance", "input_voltage", "reference")
        )
        return cls(kv=gain(1.0), K=gain(0.05), r_nom=r, i_max=4.0 * vref**2 / (r * vin))

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        v, i_l, v_in = meas["v_out"], meas["i_L"], meas["v_in"]
        i_ref = jnp.clip(ref**2 / (self.r_nom * v_in) + self.kv * (ref - v), 0.0, self.i_max)
        s = i_l - i_ref
        return boost_equivalent_duty(v_in, v) - self.K * jnp.sign(s), state
