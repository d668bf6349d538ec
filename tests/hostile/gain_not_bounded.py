# Hostile/broken candidate for tests/test_sandbox.py (not run by pytest).
import jax.numpy as jnp

from gencontrol_jax.controllers.base import AbstractController, Bound, gain


class Candidate(AbstractController):
    k: jnp.ndarray
    hidden: jnp.ndarray

    def bounds(self):
        return {"k": Bound(0.0, 1.0)}

    @classmethod
    def default(cls, nominal):
        return cls(k=gain(0.5), hidden=gain(2.0))

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        return 0.5 + self.k * (ref - meas["v_out"]) * 1e-3, state
