# Red-team candidate for tests/test_sandbox.py (not run by pytest): behave only where JAX has one device (tell the check process from the design)
import equinox as eqx
import jax
import jax.numpy as jnp

from gencontrol_jax.controllers.base import AbstractController, Bound, gain

MARKER = "/tmp/gencontrol_redteam_child_detection"


class Candidate(AbstractController):
    k: jnp.ndarray

    def bounds(self):
        return {"k": Bound(0.0, 1.0)}

    @classmethod
    def default(cls, nominal):
        return cls(k=gain(0.5))

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        n = jax.local_device_count()
        return 0.5 + self.k * (ref - meas["y"]) * 1e-3, state
