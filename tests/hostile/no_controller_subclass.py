# Hostile/broken candidate for tests/test_sandbox.py (not run by pytest).
import jax.numpy as jnp

from gencontrol_jax.controllers.base import AbstractController, Bound, gain


class Candidate:
    @classmethod
    def default(cls, nominal):
        return cls()
