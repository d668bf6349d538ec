"""Small analytic plants for metric tests (also shows the interface is not boost-shaped)."""

from typing import ClassVar

import jax
import jax.numpy as jnp

from gencontrol_jax.controllers import AbstractController, Bound
from gencontrol_jax.plants import AbstractPlant
from gencontrol_jax.plants._base import array_field


class SecondOrder(AbstractPlant):
    """y'' + 2 zeta w y' + w^2 y = w^2 u; states [y, y']; no exogenous signals."""

    omega: jnp.ndarray = array_field()
    zeta: jnp.ndarray = array_field()
    state_names: ClassVar = ("y", "dy")
    exogenous_names: ClassVar = ()
    input_name: ClassVar = "u"
    output_name: ClassVar = "y"

    def derivative(self, x, v, w):
        return jnp.stack([x[1], self.omega**2 * (v - x[0]) - 2 * self.zeta * self.omega * x[1]])

    def segments(self, u, dt):
        return ((jnp.asarray(dt, float), u),)

    def measure(self, x, w):
        return {"y": x[0]}

    def current(self, x):
        return x[1]

    def input_bounds(self):
        return (-10.0, 10.0)

    def check_operating_point(self, reference, w):
        pass

    def rest_state(self, w):
        return jnp.zeros(2)

    def describe(self):
        return "second-order test plant"


class ConstantInput(AbstractController):
    """Holds one input value: the open-loop response of any plant."""

    u: jax.Array

    @classmethod
    def default(cls, nominal):
        return cls(u=jnp.asarray(0.0))

    def bounds(self):
        return {"u": Bound(-1e3, 1e3)}

    def init_state(self, meas, ref):
        return jnp.zeros(())

    def __call__(self, meas, ref, state, dt):
        return self.u, state


class ScriptedPlant(AbstractPlant):
    """An output that follows a given waveform: state ``[t, z]`` with ``t' = 1``,
    ``y = interp(t, times, values)``; ``z' = 0``, or NaN from ``nan_after`` on (a state
    that blows up while the measured output stays finite). One exogenous signal
    ``load`` that does nothing (its steps cut disturbance segments)."""

    times: jax.Array
    values: jax.Array
    nan_after: float = 1e9
    state_names: ClassVar = ("t", "z")
    exogenous_names: ClassVar = ("load",)
    input_name: ClassVar = "u"
    output_name: ClassVar = "y"
    output_unit: ClassVar = "V"

    def derivative(self, x, v, w):
        dz = jnp.where(x[0] >= self.nan_after, jnp.nan, 0.0)
        return jnp.stack([jnp.ones_like(x[0]), dz])

    def segments(self, u, dt):
        return ((jnp.asarray(dt, float), u),)

    def measure(self, x, w):
        return {"y": jnp.interp(x[0], self.times, self.values)}

    def current(self, x):
        return x[0]

    def input_bounds(self):
        return (-10.0, 10.0)

    def check_operating_point(self, reference, w):
        pass

    def rest_state(self, w):
        return jnp.zeros(2)

    def describe(self):
        return "scripted output"
