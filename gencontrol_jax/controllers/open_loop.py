"""Open loop: a constant duty (or input), no feedback.

    d = duty

A baseline (on the paper case a fixed D = 0.5 already holds the output within about
+-2 V through both load steps, but rings at the LC resonance on start-up) and the
tool for open-loop plant checks.
"""

import jax.numpy as jnp

from gencontrol_jax.controllers.base import AbstractController, Bound, gain, nominal_value


class OpenLoop(AbstractController):
    duty: jnp.ndarray
    applies_to = ("BoostAveraged", "BoostSwitched", "BoostCPLAveraged", "BoostCPLSwitched", "Buck")

    def bounds(self):
        return {"duty": Bound(0.0, 1.0, unit="duty")}

    @classmethod
    def default(cls, nominal):
        n = "OpenLoop"
        vin, vref = (nominal_value(nominal, k, n) for k in ("input_voltage", "reference"))
        return cls(duty=gain(min(max(1.0 - vin / vref, 0.0), 1.0)))

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        return self.duty, state
