"""Lead-lag compensator with integral action (a PI "lag" section).

Continuous design law, error ``e = r - y``:

    C(s) = sign * k * (1 + s / wz) / (1 + s / (alpha wz)) * (s + wl) / s

The first section is a lead (``alpha > 1``, phase added around ``wz sqrt(alpha)``)
or a lag (``alpha < 1``); the second is the integral lag that removes the
steady-state error. Both sections are discretised with Tustin (bilinear, no prewarp),
the integral with conditional anti-windup. ``k`` is searched around
``1 / |G(j w0)|``, ``wz`` and ``wl`` around the plant's characteristic frequency.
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
    section_step,
    tustin_integral,
    tustin_section,
)


class LeadLag(AbstractContinuous):
    k: jnp.ndarray  # input units per output unit
    wz: jnp.ndarray  # lead zero, rad/s
    alpha: jnp.ndarray  # pole / zero ratio of the lead section
    wl: jnp.ndarray  # integral-lag zero, rad/s
    k_scale: float = eqx.field(static=True, default=1.0)
    w0: float = eqx.field(static=True, default=1.0)
    sign: float = eqx.field(static=True, default=1.0)
    u_min: float = eqx.field(static=True, default=-100.0)
    u_max: float = eqx.field(static=True, default=100.0)
    family = (AbstractLTI, AbstractMotorDrive)
    structure = Structure.LINEAR

    def bounds(self):
        return {
            "k": Bound(1e-3 * self.k_scale, 1e2 * self.k_scale, log=True),
            "wz": Bound(1e-2 * self.w0, 1e2 * self.w0, log=True, unit="rad/s"),
            "alpha": Bound(0.1, 100.0, log=True),
            "wl": Bound(1e-3 * self.w0, 1e1 * self.w0, log=True, unit="rad/s"),
        }

    @classmethod
    def default(cls, nominal):
        s = linear_design_scales(nominal, "LeadLag")
        return cls(
            k=gain(0.5 * s["k_scale"]),
            wz=gain(s["w0"]),
            alpha=gain(4.0),
            wl=gain(0.2 * s["w0"]),
            **s,
        )

    def feedback(self):
        wp = self.alpha * self.wz
        num = (
            self.sign
            * self.k
            * jnp.polymul(jnp.stack([self.alpha, wp]), jnp.stack([jnp.ones_like(self.wl), self.wl]))
        )
        return num, jnp.stack([jnp.ones_like(wp), wp, jnp.zeros_like(wp)])

    def init_state(self, meas, ref):
        z = jnp.zeros_like(ref)
        return {"lead": z, "z": z, "v_prev": z, "started": z}

    def __call__(self, meas, ref, state, dt):
        e = ref - meas["y"]
        wp = self.alpha * self.wz
        # (1 + s/wz) / (1 + s/wp) = (alpha s + wp) / (s + wp)
        v, lead = section_step(tustin_section(self.alpha, wp, wp, dt), state["lead"], e)
        v_prev = jnp.where(state["started"] > 0, state["v_prev"], v)
        z_new = tustin_integral(state["z"], v, v_prev, dt)

        def law(z):
            return self.sign * self.k * (v + self.wl * z)

        z = freeze_if_pushing(z_new, state["z"], law(z_new), self.sign, self.u_min, self.u_max)
        return law(z), {
            "lead": lead,
            "z": z,
            "v_prev": v,
            "started": jnp.ones_like(state["started"]),
        }
