"""PI with a notch: for plants with a lightly damped resonance (flexible modes, LC
filters), where the resonant peak would otherwise cross 0 dB again.

Continuous design law, error ``e = r - y``:

    C(s) = sign * kp * (s + wi) / s * (s^2 + 2 zeta_z wn s + wn^2) / (s^2 + 2 zeta_p wn s + wn^2)

The notch's zeros (damping ``zeta_z``, small) sit on the plant's resonance at ``wn`` and
its poles (damping ``zeta_p``, near 1) spread the cancellation, so the loop gain has no
peak there; the notch's depth is ``zeta_z / zeta_p``. Unity gain at DC and at high
frequency, so the PI part sets crossover and integral action as usual. The discrete law
is the Tustin discretisation of ``C`` (``AbstractContinuous``), with conditional
anti-windup at the input limits.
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


class PINotch(AbstractContinuous):
    kp: jnp.ndarray  # input units per output unit
    wi: jnp.ndarray  # integral corner, rad/s
    wn: jnp.ndarray  # notch centre, rad/s
    zeta_z: jnp.ndarray  # damping of the notch zeros (depth)
    zeta_p: jnp.ndarray  # damping of the notch poles (width)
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
            "wn": Bound(1e-2 * self.w0, 1e2 * self.w0, log=True, unit="rad/s"),
            "zeta_z": Bound(1e-3, 1.0, log=True),
            "zeta_p": Bound(0.1, 2.0, log=True),
        }

    @classmethod
    def default(cls, nominal):
        s = linear_design_scales(nominal, "PINotch")
        return cls(
            kp=gain(0.5 * s["k_scale"]),
            wi=gain(0.2 * s["w0"]),
            wn=gain(s["w0"]),
            zeta_z=gain(0.05),
            zeta_p=gain(0.7),
            **s,
        )

    def feedback(self):
        k = self.sign * self.kp
        one = jnp.ones_like(k)
        pi_num, pi_den = jnp.stack([k, k * self.wi]), jnp.stack([one, jnp.zeros_like(k)])
        w2 = self.wn * self.wn
        notch_num = jnp.stack([one, 2.0 * self.zeta_z * self.wn, w2])
        notch_den = jnp.stack([one, 2.0 * self.zeta_p * self.wn, w2])
        return jnp.polymul(pi_num, notch_num), jnp.polymul(pi_den, notch_den)
