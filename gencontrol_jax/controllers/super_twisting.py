"""Super-twisting sliding-mode control (Levant 1993; Moreno and Osorio 2012).

A second-order sliding mode on the current-type surface: continuous control, the
discontinuity hidden in the integral term.

    i_ref = clip(ref^2 / (R_nom v_in) + kv (v_ref - v_out), 0, i_max),  s = i_L - i_ref
    d     = 1 - v_in / v_out - lam sqrt(|s|) sign(s) + nu,   d(nu)/dt = -alpha sign(s)

``nu`` is kept within +-1 (a duty cannot move further).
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


class SuperTwisting(AbstractController):
    kv: jnp.ndarray  # A/V
    lam: jnp.ndarray  # duty / sqrt(A)
    alpha: jnp.ndarray  # duty / s
    r_nom: float = eqx.field(static=True, default=50.0)
    i_max: float = eqx.field(static=True, default=16.0)
    family = AbstractBoost
    structure = Structure.SLIDING_MODE

    def bounds(self):
        return {
            "kv": Bound(1e-2, 10.0, log=True, unit="A/V"),
            "lam": Bound(1e-4, 0.5, log=True, unit="1/sqrt(A)"),
            "alpha": Bound(1e-2, 1e3, log=True, unit="1/s"),
        }

    @classmethod
    def default(cls, nominal):
        n = "SuperTwisting"
        r, vin, vref = (
            nominal_value(nominal, k, n) for k in ("load_resistance", "input_voltage", "reference")
        )
        return cls(
            kv=gain(1.0), lam=gain(0.02), alpha=gain(5.0), r_nom=r, i_max=4.0 * vref**2 / (r * vin)
        )

    def init_state(self, meas, ref):
        return {"nu": jnp.zeros_like(ref)}

    def __call__(self, meas, ref, state, dt):
        v, i_l, v_in = meas["v_out"], meas["i_L"], meas["v_in"]
        i_ref = jnp.clip(ref**2 / (self.r_nom * v_in) + self.kv * (ref - v), 0.0, self.i_max)
        s = i_l - i_ref
        u = boost_equivalent_duty(v_in, v) - self.lam * jnp.sqrt(jnp.abs(s)) * jnp.sign(s)
        u = u + state["nu"]
        nu = jnp.clip(state["nu"] - dt * self.alpha * jnp.sign(s), -1.0, 1.0)
        return u, {"nu": nu}
