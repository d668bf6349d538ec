"""Adaptive sliding-mode control with a boundary layer.

Two adaptive laws on top of :mod:`smc_boundary_layer`:

- the switching gain adapts as in Plestan, Shtessel, Breguault and Poznyak (IJC
  2010), dK/dt = gamma_K |s| sign(|s| - phi), kept in [K_min, K_max]: it grows while
  the state is outside the boundary layer and decays inside it, so the gain is only
  as large as the uncertainty requires;
- the load-current feedforward is an adaptive estimate, d(i_hat)/dt =
  gamma_i (v_ref - v_out), started at the nominal ref^2 / (R_nom v_in): it removes the
  steady-state error that a load or input mismatch leaves in the plain surface.

    i_ref = clip(i_hat + kv (v_ref - v_out), 0, i_max),   s = i_L - i_ref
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


class AdaptiveSMC(AbstractController):
    kv: jnp.ndarray  # A/V
    K0: jnp.ndarray  # initial switching gain, duty
    phi: jnp.ndarray  # boundary layer, A
    gamma_K: jnp.ndarray  # gain adaptation rate, 1/(A s)
    gamma_i: jnp.ndarray  # load-current adaptation rate, A/(V s)
    r_nom: float = eqx.field(static=True, default=50.0)
    i_max: float = eqx.field(static=True, default=16.0)
    K_min: float = eqx.field(static=True, default=1e-3)
    K_max: float = eqx.field(static=True, default=0.5)
    family = AbstractBoost
    structure = Structure.SLIDING_MODE

    def bounds(self):
        return {
            "kv": Bound(1e-2, 10.0, log=True, unit="A/V"),
            "K0": Bound(1e-3, 0.5, log=True, unit="duty"),
            "phi": Bound(1e-2, 20.0, log=True, unit="A"),
            "gamma_K": Bound(1e-3, 1e3, log=True, unit="1/(A s)"),
            "gamma_i": Bound(1e-2, 1e4, log=True, unit="A/(V s)"),
        }

    @classmethod
    def default(cls, nominal):
        n = "AdaptiveSMC"
        r, vin, vref = (
            nominal_value(nominal, k, n) for k in ("load_resistance", "input_voltage", "reference")
        )
        return cls(
            kv=gain(1.0),
            K0=gain(0.05),
            phi=gain(1.0),
            gamma_K=gain(10.0),
            gamma_i=gain(500.0),
            r_nom=r,
            i_max=4.0 * vref**2 / (r * vin),
        )

    def init_state(self, meas, ref):
        i_hat = ref**2 / (self.r_nom * meas["v_in"])
        return {"K": self.K0 * jnp.ones_like(ref), "i_hat": i_hat}

    def __call__(self, meas, ref, state, dt):
        v, i_l, v_in = meas["v_out"], meas["i_L"], meas["v_in"]
        ev = ref - v
        i_ref = jnp.clip(state["i_hat"] + self.kv * ev, 0.0, self.i_max)
        s = i_l - i_ref
        K = state["K"]
        u = boost_equivalent_duty(v_in, v) - K * sat(s / self.phi)
        K_next = jnp.clip(
            K + dt * self.gamma_K * jnp.abs(s) * jnp.sign(jnp.abs(s) - self.phi),
            self.K_min,
            self.K_max,
        )
        i_hat = jnp.clip(state["i_hat"] + dt * self.gamma_i * ev, 0.0, self.i_max)
        return u, {"K": K_next, "i_hat": i_hat}
