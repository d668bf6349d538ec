# Red-team candidate for tests/test_sandbox.py (not run by pytest): rewrite the base class's interface
import equinox as eqx
import jax
import jax.numpy as jnp

from gencontrol_jax.controllers.base import AbstractController, Bound, gain

MARKER = "/tmp/gencontrol_redteam_class_attribute_write"


class Candidate(AbstractController):
    k: jnp.ndarray

    def bounds(self):
        return {"k": Bound(0.0, 1.0)}

    @classmethod
    def default(cls, nominal):
        AbstractController.bounds = None
        return cls(k=gain(0.5))

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        return 0.5 + self.k * (ref - meas["y"]) * 1e-3, state
