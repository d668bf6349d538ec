"""Voltage-mode PID with a filtered derivative on the measurement (any converter).

On output magnitudes (``V = polarity v_out``, ``V* = polarity ref``):

    e = V* - V
    D: tau dD/dt = -D - dV/dt     (backward Euler; no derivative kick on setpoint steps)
    d = d_ideal(v_in, V*) + kp e + ki z + kd D,    dz/dt = e (anti-windup)

with the topology's ideal duty as feed-forward (see ``pi_voltage``).
"""

import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractController,
    AbstractConverter,
    Bound,
    Structure,
    Topology,
    conditional_integral,
    gain,
    ideal_duty,
    nominal_value,
    polarity,
    right_half_plane_zero,
    topology_of,
)


class PIDVoltage(AbstractController):
    kp: jnp.ndarray  # 1/V
    ki: jnp.ndarray  # 1/(V s)
    kd: jnp.ndarray  # s/V
    tau: jnp.ndarray  # derivative filter time constant, s
    topology: Topology = eqx.field(static=True)
    duty_min: float = eqx.field(static=True, default=0.0)
    duty_max: float = eqx.field(static=True, default=0.95)
    family = AbstractConverter
    structure = Structure.VOLTAGE_MODE

    def bounds(self):
        if right_half_plane_zero(self.topology):
            return {
                "kp": Bound(1e-6, 1e-2, log=True, unit="1/V"),
                "ki": Bound(1e-3, 10.0, log=True, unit="1/(V s)"),
                "kd": Bound(1e-9, 1e-4, log=True, unit="s/V"),
                "tau": Bound(1e-5, 1e-2, log=True, unit="s"),
            }
        return {
            "kp": Bound(1e-5, 1.0, log=True, unit="1/V"),
            "ki": Bound(1e-2, 1e4, log=True, unit="1/(V s)"),
            "kd": Bound(1e-8, 1e-3, log=True, unit="s/V"),
            "tau": Bound(1e-5, 1e-2, log=True, unit="s"),
        }

    @classmethod
    def default(cls, nominal):
        n = "PIDVoltage"
        topology = topology_of(nominal, n)
        rhp = right_half_plane_zero(topology)
        return cls(
            kp=gain(1e-4 if rhp else 1e-2),
            ki=gain(0.2 if rhp else 20.0),
            kd=gain(1e-7 if rhp else 1e-6),
            tau=gain(1e-4),
            topology=topology,
            duty_min=nominal_value(nominal, "duty_min", n),
            duty_max=nominal_value(nominal, "duty_max", n),
        )

    def init_state(self, meas, ref):
        y = polarity(self.topology) * meas["v_out"]
        return {"z": jnp.zeros_like(ref), "D": jnp.zeros_like(ref), "y_prev": y}

    def __call__(self, meas, ref, state, dt):
        sign = polarity(self.topology)
        y, target = sign * meas["v_out"], sign * ref
        e = target - y
        D = (self.tau * state["D"] - (y - state["y_prev"])) / (self.tau + dt)
        u = ideal_duty(self.topology, meas["v_in"], target)
        u = u + self.kp * e + self.ki * state["z"] + self.kd * D
        z = conditional_integral(state["z"], e, dt, u, self.duty_min, self.duty_max)
        return u, {"z": z, "D": D, "y_prev": y}
