"""Open loop: a constant duty (or input), no feedback.

    d = duty

A baseline (the default is the topology's ideal duty at the reference; on the paper
case a fixed D = 0.5 already holds the output within about +-2 V through both load
steps, but rings at the LC resonance on start-up) and the tool for open-loop plant
checks.
"""

import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractController,
    AbstractConverter,
    Bound,
    Structure,
    gain,
    ideal_duty,
    nominal_value,
    topology_of,
)


class OpenLoop(AbstractController):
    duty: jnp.ndarray
    family = AbstractConverter
    structure = Structure.OPEN_LOOP

    def bounds(self):
        return {"duty": Bound(0.0, 1.0, unit="duty")}

    @classmethod
    def default(cls, nominal):
        n = "OpenLoop"
        vin, vref = (nominal_value(nominal, k, n) for k in ("input_voltage", "reference"))
        duty = float(ideal_duty(topology_of(nominal, n), vin, abs(vref)))
        return cls(duty=gain(min(max(duty, 0.0), 1.0)))

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        return self.duty, state
