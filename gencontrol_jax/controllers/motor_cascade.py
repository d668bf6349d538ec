"""Cascaded speed / current PI for a DC motor, parametrised by loop bandwidths.

Inner current loop (pole-zero cancellation of the armature ``R + s L``), with
back-EMF feedforward and conditional anti-windup at the voltage limit:

    u = K w + L wc (i_ref - i) + R wc z_i,        dz_i/dt = i_ref - i

Outer speed loop (PI, the integral corner ``ws / ratio`` below the crossover),
its output clipped to the current limit (the drive's current limit) with
conditional anti-windup:

    i_ref = clip(J ws / K * ((r - w) + ws / ratio * z_w), -i_max, i_max)

The integrals use the trapezoidal (Tustin) rule. Tuned: ``wc``, ``ws``, ``ratio``.
"""

import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractController,
    Bound,
    DCMotor,
    Structure,
    freeze_if_pushing,
    gain,
    nominal_value,
    tustin_integral,
)


class MotorCascade(AbstractController):
    wc: jnp.ndarray  # current-loop bandwidth, rad/s
    ws: jnp.ndarray  # speed-loop crossover, rad/s
    ratio: jnp.ndarray  # ws / (integral corner)
    r: float = eqx.field(static=True, default=1.0)
    l: float = eqx.field(static=True, default=1e-3)
    k: float = eqx.field(static=True, default=0.05)
    j: float = eqx.field(static=True, default=1e-4)
    i_max: float = eqx.field(static=True, default=10.0)
    u_max: float = eqx.field(static=True, default=24.0)
    family = DCMotor
    structure = Structure.CURRENT_MODE

    def bounds(self):
        w_el = self.r / self.l  # the armature's electrical corner
        return {
            "wc": Bound(0.5 * w_el, 50.0 * w_el, log=True, unit="rad/s"),
            "ws": Bound(0.005 * w_el, 5.0 * w_el, log=True, unit="rad/s"),
            "ratio": Bound(1.5, 50.0, log=True),
        }

    @classmethod
    def default(cls, nominal):
        n = "MotorCascade"
        r, l = nominal_value(nominal, "resistance", n), nominal_value(nominal, "inductance", n)
        return cls(
            wc=gain(5.0 * r / l),
            ws=gain(0.3 * r / l),
            ratio=gain(5.0),
            r=r,
            l=l,
            k=nominal_value(nominal, "torque_constant", n),
            j=nominal_value(nominal, "inertia", n),
            i_max=nominal_value(nominal, "current_limit", n),
            u_max=nominal_value(nominal, "voltage_limit", n),
        )

    def init_state(self, meas, ref):
        z = jnp.zeros_like(ref)
        return {"zw": z, "ew": ref - meas["omega"], "zi": z, "ei": z}

    def __call__(self, meas, ref, state, dt):
        om, i = meas["omega"], meas["i"]
        ew = ref - om
        kp_w = self.j * self.ws / self.k
        zw_new = tustin_integral(state["zw"], ew, state["ew"], dt)

        def speed_law(z):
            return kp_w * (ew + self.ws / self.ratio * z)

        zw = freeze_if_pushing(zw_new, state["zw"], speed_law(zw_new), 1.0, -self.i_max, self.i_max)
        i_ref = jnp.clip(speed_law(zw), -self.i_max, self.i_max)
        ei = i_ref - i
        zi_new = tustin_integral(state["zi"], ei, state["ei"], dt)

        def current_law(z):
            return self.k * om + self.l * self.wc * ei + self.r * self.wc * z

        zi = freeze_if_pushing(
            zi_new, state["zi"], current_law(zi_new), 1.0, -self.u_max, self.u_max
        )
        return current_law(zi), {"zw": zw, "ew": ew, "zi": zi, "ei": ei}
