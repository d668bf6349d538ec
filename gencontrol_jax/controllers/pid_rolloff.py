"""PID on the error with a second-order roll-off (a unity-feedback ``C(s)``).

Continuous design law, error ``e = r - y``:

    C(s) = sign * kp * (s^2 / wd + s + wi) / (s * (1 + s / wr)^2)

that is ``kp (1 + wi / s + s / wd)`` behind two poles at ``wr``, which bound the
high-frequency gain (noise, unmodelled lags) and make ``C`` proper. The discrete law is
the Tustin discretisation of ``C`` (``AbstractContinuous``), with conditional
anti-windup at the input limits. ``kp`` is searched around ``1 / |G(j w0)|``, the
corners around the plant's characteristic frequency ``w0``.
"""

import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractContinuous,
    AbstractLTI,
    Bound,
    gain,
    linear_design_scales,
)


class PIDRolloff(AbstractContinuous):
    kp: jnp.ndarray  # input units per output unit
    wi: jnp.ndarray  # integral corner, rad/s
    wd: jnp.ndarray  # derivative corner (Td = 1 / wd), rad/s
    wr: jnp.ndarray  # roll-off (double pole), rad/s
    k_scale: float = eqx.field(static=True, default=1.0)
    w0: float = eqx.field(static=True, default=1.0)
    sign: float = eqx.field(static=True, default=1.0)
    u_min: float = eqx.field(static=True, default=-100.0)
    u_max: float = eqx.field(static=True, default=100.0)
    family = AbstractLTI

    def bounds(self):
        return {
            "kp": Bound(1e-3 * self.k_scale, 1e2 * self.k_scale, log=True),
            "wi": Bound(1e-3 * self.w0, 1e1 * self.w0, log=True, unit="rad/s"),
            "wd": Bound(1e-2 * self.w0, 1e2 * self.w0, log=True, unit="rad/s"),
            "wr": Bound(1e-1 * self.w0, 1e3 * self.w0, log=True, unit="rad/s"),
        }

    @classmethod
    def default(cls, nominal):
        s = linear_design_scales(nominal, "PIDRolloff")
        return cls(
            kp=gain(0.5 * s["k_scale"]),
            wi=gain(0.2 * s["w0"]),
            wd=gain(2.0 * s["w0"]),
            wr=gain(20.0 * s["w0"]),
            **s,
        )

    def feedback(self):
        k = self.sign * self.kp
        num = k * jnp.stack([1.0 / self.wd, jnp.ones_like(self.wi), self.wi])
        rolloff = jnp.stack([1.0 / self.wr, jnp.ones_like(self.wr)])
        den = jnp.concatenate([jnp.polymul(rolloff, rolloff), jnp.zeros(1, k.dtype)])
        return num, den
