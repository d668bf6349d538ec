"""Sliding-mode control with a boundary layer (Slotine and Sastry, 1983).

The current-type surface of :mod:`smc` with ``sign(s)`` replaced by the
saturation ``sat(s / phi)``: inside the layer |s| < phi the law is linear and the
chattering disappears; outside it is the reaching law.

    i_ref = clip(ref^2 / (R_nom v_in) + kv (v_ref - v_out), 0, i_max)
    s     = i_L - i_ref
    d     = 1 - v_in / v_out - K sat(s / phi)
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
    sat,
)


class SMCBoundaryLayer(AbstractController):
    kv: jnp.ndarray  # A/V
    K: jnp.ndarray  # duty
    phi: jnp.ndarray  # boundary-layer width, A
    r_nom: float = eqx.field(static=True, default=50.0)
    i_max: float = eqx.field(static=True, default=16.0)
    family = AbstractBoost
    structure = Structure.SLIDING_MODE

    def bounds(self):
        return {
            "kv": Bound(1e-2, 10.0, log=True, unit="A/V"),
            "K": Bound(1e-3, 0.5, log=True, unit="duty"),
            "phi": Bound(1e-2, 20.0, log=True, unit="A"),
        }

    @classmethod
    def default(cls, nominal):
        n = "SMCBoundaryLayer"
        r, vin, vref = (
            nominal_value(nominal, k, n) for k in ("load_resistance", "input_voltage", "reference")
        )
        return cls(
            kv=gain(1.0), K=gain(0.05), phi=gain(1.0), r_nom=r, i_max=4.0 * vref**2 / (r * vin)
        )

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        v, i_l, v_in = meas["v_out"], meas["i_L"], meas["v_in"]
        i_ref = jnp.clip(ref**2 / (self.r_nom * v_in) + self.kv * (ref - v), 0.0, self.i_max)
        s = i_l - i_ref
        return boost_equivalent_duty(v_in, v) - self.K * sat(s / self.phi), state
