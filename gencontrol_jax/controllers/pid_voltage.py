"""Voltage-mode PID with a first-order filtered derivative on the measurement.

e = v_ref - v_out
D: tau dD/dt = -D - dv_out/dt   (backward Euler; no derivative kick on setpoint steps)
d = (1 - v_in / v_ref) + kp e + ki z + kd D,    dz/dt = e (anti-windup)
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


class PIDVoltage(AbstractController):
    kp: jnp.ndarray  # 1/V
    ki: jnp.ndarray  # 1/(V s)
    kd: jnp.ndarray  # s/V
    tau: jnp.ndarray  # derivative filter time constant, s
    duty_min: float = eqx.field(static=True, default=0.0)
    duty_max: float = eqx.field(static=True, default=0.95)
    applies_to = ("BoostAveraged", "BoostSwitched", "BoostCPLAveraged", "BoostCPLSwitched", "Buck")

    def bounds(self):
        return {
            "kp": Bound(1e-6, 1e-2, log=True, unit="1/V"),
            "ki": Bound(1e-3, 10.0, log=True, unit="1/(V s)"),
            "kd": Bound(1e-9, 1e-4, log=True, unit="s/V"),
            "tau": Bound(1e-5, 1e-2, log=True, unit="s"),
        }

    @classmethod
    def default(cls, nominal):
        return cls(
            kp=gain(1e-4),
            ki=gain(0.2),
            kd=gain(1e-7),
            tau=gain(1e-4),
            duty_min=nominal_value(nominal, "duty_min", "PIDVoltage"),
            duty_max=nominal_value(nominal, "duty_max", "PIDVoltage"),
        )

    def init_state(self, meas, ref):
        return {"z": jnp.zeros_like(ref), "D": jnp.zeros_like(ref), "y_prev": meas["v_out"]}

    def __call__(self, meas, ref, state, dt):
        y = meas["v_out"]
        e = ref - y
        D = (self.tau * state["D"] - (y - state["y_prev"])) / (self.tau + dt)
        u = 1.0 - meas["v_in"] / ref + self.kp * e + self.ki * state["z"] + self.kd * D
        z = conditional_integral(state["z"], e, dt, u, self.duty_min, self.duty_max)
        return u, {"z": z, "D": D, "y_prev": y}
