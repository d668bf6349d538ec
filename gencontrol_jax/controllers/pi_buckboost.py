"""Voltage-mode PI for the inverting buck-boost (on magnitudes, ideal-duty feedforward).

    e = V* - V,  V = -v_out, V* = -ref
    d = V* / (V* + v_in) + kp e + ki z,   dz/dt = e   (conditional anti-windup)

A single voltage loop through the duty-to-voltage path, whose right-half-plane zero
limits the bandwidth it can reach.
"""

import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractController,
    Bound,
    conditional_integral,
    gain,
    nominal_value,
)


class PIBuckBoost(AbstractController):
    kp: jnp.ndarray  # 1/V
    ki: jnp.ndarray  # 1/(V s)
    duty_min: float = eqx.field(static=True, default=0.0)
    duty_max: float = eqx.field(static=True, default=0.9)
    applies_to = ("BuckBoostAveraged", "BuckBoostSwitched")

    def bounds(self):
        return {
            "kp": Bound(1e-5, 0.1, log=True, unit="1/V"),
            "ki": Bound(1e-3, 100.0, log=True, unit="1/(V s)"),
        }

    @classmethod
    def default(cls, nominal):
        n = "PIBuckBoost"
        return cls(
            kp=gain(1e-3),
            ki=gain(1.0),
            duty_min=nominal_value(nominal, "duty_min", n),
            duty_max=nominal_value(nominal, "duty_max", n),
        )

    def init_state(self, meas, ref):
        return {"z": jnp.zeros_like(ref)}

    def __call__(self, meas, ref, state, dt):
        target = -ref
        e = target - (-meas["v_out"])
        u = target / (target + meas["v_in"]) + self.kp * e + self.ki * state["z"]
        z = conditional_integral(state["z"], e, dt, u, self.duty_min, self.duty_max)
        return u, {"z": z}
