"""Cascaded PI, average current mode (Dixon, Unitrode U-140, 1990).

Outer voltage loop sets the inductor-current reference, inner current loop sets
the duty (with the ideal duty as feedforward):

    i_ref = clip(ref^2 / (R_nom v_in) + kpv e_v + kiv z_v, 0, i_max),  e_v = v_ref - v_out
    d     = (1 - v_in / v_out) + kpi e_i + kii z_i,                    e_i = i_ref - i_L

Both integrators use conditional anti-windup.
"""

import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractController,
    Bound,
    boost_equivalent_duty,
    conditional_integral,
    gain,
    nominal_value,
)


class CascadedPI(AbstractController):
    kpv: jnp.ndarray  # A/V
    kiv: jnp.ndarray  # A/(V s)
    kpi: jnp.ndarray  # 1/A
    kii: jnp.ndarray  # 1/(A s)
    r_nom: float = eqx.field(static=True, default=50.0)
    i_max: float = eqx.field(static=True, default=16.0)
    duty_min: float = eqx.field(static=True, default=0.0)
    duty_max: float = eqx.field(static=True, default=0.95)
    applies_to = ("BoostAveraged", "BoostSwitched", "BoostCPLAveraged", "BoostCPLSwitched")

    def bounds(self):
        return {
            "kpv": Bound(1e-2, 20.0, log=True, unit="A/V"),
            "kiv": Bound(0.1, 1e4, log=True, unit="A/(V s)"),
            "kpi": Bound(1e-3, 1.0, log=True, unit="1/A"),
            "kii": Bound(0.1, 1e4, log=True, unit="1/(A s)"),
        }

    @classmethod
    def default(cls, nominal):
        n = "CascadedPI"
        r, vin, vref = (
            nominal_value(nominal, k, n) for k in ("load_resistance", "input_voltage", "reference")
        )
        return cls(
            kpv=gain(1.0),
            kiv=gain(100.0),
            kpi=gain(0.05),
            kii=gain(20.0),
            r_nom=r,
            i_max=4.0 * vref**2 / (r * vin),
            duty_min=nominal_value(nominal, "duty_min", n),
            duty_max=nominal_value(nominal, "duty_max", n),
        )

    def init_state(self, meas, ref):
        z = jnp.zeros_like(ref)
        return {"zv": z, "zi": z}

    def __call__(self, meas, ref, state, dt):
        v, i_l, v_in = meas["v_out"], meas["i_L"], meas["v_in"]
        ev = ref - v
        i_unc = ref**2 / (self.r_nom * v_in) + self.kpv * ev + self.kiv * state["zv"]
        i_ref = jnp.clip(i_unc, 0.0, self.i_max)
        zv = conditional_integral(state["zv"], ev, dt, i_unc, 0.0, self.i_max)
        ei = i_ref - i_l
        u = boost_equivalent_duty(v_in, v) + self.kpi * ei + self.kii * state["zi"]
        zi = conditional_integral(state["zi"], ei, dt, u, self.duty_min, self.duty_max)
        return u, {"zv": zv, "zi": zi}
