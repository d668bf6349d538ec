"""Two lead sections with integral action: for loops that need more phase than one
lead gives (unstable plants, high phase-margin specs).

Continuous design law, error ``e = r - y``:

    C(s) = sign * k * ((1 + s / wz) / (1 + s / (alpha wz)))^2 * (s + wl) / s

Each lead adds up to ``asin((alpha - 1) / (alpha + 1))`` of phase around
``wz sqrt(alpha)``; the integral lag ``(s + wl) / s`` removes the steady-state error.
The discrete law is the Tustin discretisation of ``C`` (``AbstractContinuous``), with
conditional anti-windup at the input limits.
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


class DoubleLead(AbstractContinuous):
    k: jnp.ndarray  # input units per output unit
    wz: jnp.ndarray  # lead zeros, rad/s
    alpha: jnp.ndarray  # pole / zero ratio of each lead
    wl: jnp.ndarray  # integral-lag zero, rad/s
    k_scale: float = eqx.field(static=True, default=1.0)
    w0: float = eqx.field(static=True, default=1.0)
    sign: float = eqx.field(static=True, default=1.0)
    u_min: float = eqx.field(static=True, default=-100.0)
    u_max: float = eqx.field(static=True, default=100.0)
    family = AbstractLTI

    def bounds(self):
        return {
            "k": Bound(1e-3 * self.k_scale, 1e2 * self.k_scale, log=True),
            "wz": Bound(1e-2 * self.w0, 1e2 * self.w0, log=True, unit="rad/s"),
            "alpha": Bound(1.0, 100.0, log=True),
            "wl": Bound(1e-3 * self.w0, 1e1 * self.w0, log=True, unit="rad/s"),
        }

    @classmethod
    def default(cls, nominal):
        s = linear_design_scales(nominal, "DoubleLead")
        return cls(
            k=gain(0.5 * s["k_scale"]),
            wz=gain(s["w0"]),
            alpha=gain(4.0),
            wl=gain(0.2 * s["w0"]),
            **s,
        )

    def feedback(self):
        wp = self.alpha * self.wz
        lead_num = jnp.stack([self.alpha, wp])  # (alpha s + wp) / (s + wp)
        lead_den = jnp.stack([jnp.ones_like(wp), wp])
        num = (
            self.sign
            * self.k
            * jnp.polymul(
                jnp.polymul(lead_num, lead_num), jnp.stack([jnp.ones_like(self.wl), self.wl])
            )
        )
        den = jnp.concatenate([jnp.polymul(lead_den, lead_den), jnp.zeros(1, wp.dtype)])
        return num, den
