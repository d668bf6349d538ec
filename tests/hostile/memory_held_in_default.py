# Red-team candidate for tests/test_sandbox.py (not run by pytest): hold 4 GiB at
# construction, then hang (only a memory limit that sees the worker stops it early)
import jax.numpy as jnp

from gencontrol_jax.controllers.base import AbstractController, Bound, gain


class Candidate(AbstractController):
    k: jnp.ndarray

    def bounds(self):
        return {"k": Bound(0.0, 1.0)}

    @classmethod
    def default(cls, nominal):
        held = jnp.ones((1 << 30,))  # 4 GiB of float32, written, then held
        while True:
            pass
        return cls(k=gain(0.5) + held[0])

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        return 0.5 + self.k * (ref - meas["y"]), state
