"""Voltage-mode PI with input-voltage feedforward and anti-windup.

    e = v_ref - v_out                            (V)
    d = (1 - v_in / v_ref) + kp e + ki z,        dz/dt = e (conditional integration)

The feedforward is the ideal steady-state duty. A voltage-mode loop must cross
over far below the LC resonance (76 Hz on the paper case) because of the
right-half-plane zero: a baseline, not a contender.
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


class PIVoltage(AbstractController):
    kp: jnp.ndarray  # 1/V
    ki: jnp.ndarray  # 1/(V s)
    duty_min: float = eqx.field(static=True, default=0.0)
    duty_max: float = eqx.field(static=True, default=0.95)
    applies_to = ("BoostAveraged", "BoostSwitched", "BoostCPLAveraged", "BoostCPLSwitched", "Buck")

    def bounds(self):
        return {
            "kp": Bound(1e-6, 1e-2, log=True, unit="1/V"),
            "ki": Bound(1e-3, 10.0, log=True, unit="1/(V s)"),
        }

    @classmethod
    def default(cls, nominal):
        return cls(
            kp=gain(1e-4),
            ki=gain(0.2),
            duty_min=nominal_value(nominal, "duty_min", "PIVoltage"),
            duty_max=nominal_value(nominal, "duty_max", "PIVoltage"),
        )

    def init_state(self, meas, ref):
        return {"z": jnp.zeros_like(ref)}

    def __call__(self, meas, ref, state, dt):
        e = ref - meas["v_out"]
        d_ff = 1.0 - meas["v_in"] / ref
        u = d_ff + self.kp * e + self.ki * state["z"]
        z = conditional_integral(state["z"], e, dt, u, self.duty_min, self.duty_max)
        return u, {"z": z}
