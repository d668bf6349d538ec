"""PID controller with a filtered derivative on the measurement.

Continuous design law (``e = r - y``; the derivative acts on ``-y`` so a reference
step gives no derivative kick):

    u = sign * kp * ( e + wi / s * e - (s / wd) / (1 + s / (N wd)) * y ),   N = 10

The integral uses the trapezoidal (Tustin) rule with conditional anti-windup; the
filtered derivative ``N s / (s + N wd)`` is discretised with Tustin too (no prewarp;
the suggested control period keeps ``N wd dt`` small). Gains are searched relative to
the plant scale: ``kp`` around ``1 / |G(j w0)|``, ``wi`` and ``wd`` around ``w0``.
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
    pid_transfer_functions,
    tustin_integral,
    tustin_section,
)


class PID(AbstractContinuous):
    kp: jnp.ndarray  # input units per output unit
    wi: jnp.ndarray  # integral corner, rad/s
    wd: jnp.ndarray  # derivative corner (Td = 1 / wd), rad/s
    n_filter: float = eqx.field(static=True, default=10.0)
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
            "wd": Bound(1e-2 * self.w0, 1e2 * self.w0, log=True, unit="rad/s"),
        }

    @classmethod
    def default(cls, nominal):
        s = linear_design_scales(nominal, "PID")
        return cls(
            kp=gain(0.5 * s["k_scale"]),
            wi=gain(0.2 * s["w0"]),
            wd=gain(2.0 * s["w0"]),
            **s,
        )

    def pid_sections(self):
        return pid_transfer_functions(self.sign * self.kp, self.wi, self.wd, self.n_filter)

    def feedback(self):
        return self.pid_sections()[0]

    def prefilter(self):  # the derivative acts on the measurement only
        return self.pid_sections()[1]

    def init_state(self, meas, ref):
        z = jnp.zeros_like(ref)
        return {"z": z, "e_prev": ref - meas["y"], "d": z, "y_prev": meas["y"]}

    def __call__(self, meas, ref, state, dt):
        y = meas["y"]
        e = ref - y
        # Tustin of N s / (s + N wd) has beta1 = -beta0, so it acts on the increment of
        # -y: d = beta0 (y_prev - y) - alpha1 d_prev (at rest for a constant y, no kick)
        beta0, _, alpha1 = tustin_section(self.n_filter, 0.0, self.n_filter * self.wd, dt)
        deriv = beta0 * (state["y_prev"] - y) - alpha1 * state["d"]
        z_new = tustin_integral(state["z"], e, state["e_prev"], dt)

        def law(z):
            return self.sign * self.kp * (e + self.wi * z + deriv)

        z = freeze_if_pushing(z_new, state["z"], law(z_new), self.sign, self.u_min, self.u_max)
        return law(z), {"z": z, "e_prev": e, "d": deriv, "y_prev": y}
