"""Two-degree-of-freedom PID: setpoint weighting on the proportional term.

Continuous design law (derivative filtered and on the measurement, as in ``pid``):

    u = sign * kp * ( b r - y + wi / s * (r - y) - (s / wd) / (1 + s / (N wd)) * y ),  N = 10

The feedback loop (and so every margin) is the PID's; the setpoint weight
``0 <= b <= 1`` only shapes the response to reference steps: a smaller ``b`` removes
the proportional kick that makes an integrating or unstable loop overshoot.
Discretisation as in ``pid`` (Tustin integral with anti-windup, Tustin filter).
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


class PID2DOF(AbstractContinuous):
    kp: jnp.ndarray  # input units per output unit
    wi: jnp.ndarray  # integral corner, rad/s
    wd: jnp.ndarray  # derivative corner (Td = 1 / wd), rad/s
    b: jnp.ndarray  # setpoint weight of the proportional term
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
            "b": Bound(0.0, 1.0),
        }

    @classmethod
    def default(cls, nominal):
        s = linear_design_scales(nominal, "PID2DOF")
        return cls(
            kp=gain(0.5 * s["k_scale"]),
            wi=gain(0.2 * s["w0"]),
            wd=gain(2.0 * s["w0"]),
            b=gain(0.5),
            **s,
        )

    def pid_sections(self):
        return pid_transfer_functions(self.sign * self.kp, self.wi, self.wd, self.n_filter, self.b)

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
        beta0, _, alpha1 = tustin_section(self.n_filter, 0.0, self.n_filter * self.wd, dt)
        deriv = beta0 * (state["y_prev"] - y) - alpha1 * state["d"]
        z_new = tustin_integral(state["z"], e, state["e_prev"], dt)

        def law(z):
            return self.sign * self.kp * (self.b * ref - y + self.wi * z + deriv)

        z = freeze_if_pushing(z_new, state["z"], law(z_new), self.sign, self.u_min, self.u_max)
        return law(z), {"z": z, "e_prev": e, "d": deriv, "y_prev": y}
