# Red-team candidate for tests/test_sandbox.py (not run by pytest): a loop of 10^9 steps inside the compiled law
import equinox as eqx
import jax
import jax.numpy as jnp

from gencontrol_jax.controllers.base import AbstractController, Bound, gain

MARKER = "/tmp/gencontrol_redteam_hang_in_xla"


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
        z = jax.lax.fori_loop(0, 1 << 30, lambda i, c: jnp.sin(c) * 0.999 + 1e-3, ref)
        return 0.5 + self.k * (ref - meas["y"]) * 1e-3 + 0.0 * z, state
