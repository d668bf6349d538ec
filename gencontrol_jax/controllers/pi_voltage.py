"""Voltage-mode PI with the ideal duty as feed-forward and anti-windup (any converter).

Works on output magnitudes (``V = polarity v_out``, ``V* = polarity ref``; the
polarity is -1 for the inverting buck-boost):

    e = V* - V                                   (V)
    d = d_ideal(v_in, V*) + kp e + ki z,         dz/dt = e (conditional integration)

``d_ideal`` is the topology's ideal steady-state duty (``1 - v_in / V*`` for a boost,
``V* / v_in`` for a buck, ``V* / (V* + v_in)`` for a buck-boost). Where the
duty-to-output path has a right-half-plane zero (boost, buck-boost) the loop must cross
over far below the LC resonance (76 Hz on the paper case), so its gains are searched
in a low range: a baseline there, not a contender. On a buck it is a proper design.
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


class PIVoltage(AbstractController):
    kp: jnp.ndarray  # 1/V
    ki: jnp.ndarray  # 1/(V s)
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
            }
        return {
            "kp": Bound(1e-5, 1.0, log=True, unit="1/V"),
            "ki": Bound(1e-2, 1e4, log=True, unit="1/(V s)"),
        }

    @classmethod
    def default(cls, nominal):
        n = "PIVoltage"
        topology = topology_of(nominal, n)
        rhp = right_half_plane_zero(topology)
        return cls(
            kp=gain(1e-4 if rhp else 1e-2),
            ki=gain(0.2 if rhp else 20.0),
            topology=topology,
            duty_min=nominal_value(nominal, "duty_min", n),
            duty_max=nominal_value(nominal, "duty_max", n),
        )

    def init_state(self, meas, ref):
        return {"z": jnp.zeros_like(ref)}

    def __call__(self, meas, ref, state, dt):
        sign = polarity(self.topology)
        target = sign * ref
        e = target - sign * meas["v_out"]
        u = ideal_duty(self.topology, meas["v_in"], target) + self.kp * e + self.ki * state["z"]
        z = conditional_integral(state["z"], e, dt, u, self.duty_min, self.duty_max)
        return u, {"z": z}
