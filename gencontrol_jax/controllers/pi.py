"""PI controller for a transfer-function (or any single-output) plant.

Continuous design law, error ``e = r - y``:

    C(s) = sign * kp * (1 + wi / s)

discretised with the trapezoidal (Tustin) rule for the integral, with conditional
anti-windup at the input limits. ``sign`` is the sign of the plant's gain (so ``kp``
is always positive); ``kp`` is searched relative to ``1 / |G(j w0)|`` and ``wi``
relative to the plant's characteristic frequency ``w0``.
"""

import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractContinuous,
    AbstractLTI,
    AbstractMotorDrive,
    Bound,
    Structure,
    freeze_if_pushing,
    gain,
    linear_design_scales,
    tustin_integral,
)


class PI(AbstractContinuous):
    kp: jnp.ndarray  # input units per output unit
    wi: jnp.ndarray  # integral corner frequency, rad/s
    k_scale: float = eqx.field(static=True, default=1.0)
    w0: float = eqx.field(static=True, default=1.0)
    sign: float = eqx.field(static=True, default=1.0)
    u_min: float = eqx.field(static=True, default=-100.0)
    u_max: float = eqx.field(static=True, default=100.0)
    family = (AbstractLTI, AbstractMotorDrive)
    structure = Structure.LINEAR

    def bounds(self):
        return {
            "kp": Bound(1e-3 * self.k_scale, 1e2 * self.k_scale, log=True),
            "wi": Bound(1e-3 * self.w0, 1e1 * self.w0, log=True, unit="rad/s"),
        }

    @classmethod
    def default(cls, nominal):
        s = linear_design_scales(nominal, "PI")
        return cls(
            kp=gain(0.5 * s["k_scale"]),
            wi=gain(0.2 * s["w0"]),
            **s,
        )

    def feedback(self):
        k = self.sign * self.kp
        return jnp.stack([k, k * self.wi]), jnp.stack([jnp.ones_like(k), jnp.zeros_like(k)])

    def init_state(self, meas, ref):
        return {"z": jnp.zeros_like(ref), "e_prev": ref - meas["y"]}

    def __call__(self, meas, ref, state, dt):
        e = ref - meas["y"]
        z_new = tustin_integral(state["z"], e, state["e_prev"], dt)
        u = self.sign * self.kp * (e + self.wi * z_new)
        z = freeze_if_pushing(z_new, state["z"], u, self.sign, self.u_min, self.u_max)
        u = self.sign * self.kp * (e + self.wi * z)
        return u, {"z": z, "e_prev": e}
