"""Cascaded PI (average current mode) for the inverting buck-boost.

Works on magnitudes (``V = -v_out > 0``, ``V* = -ref``). The outer voltage loop sets
the inductor-current reference with the load feedforward ``V* (V* + v_in) / (R v_in)``
(the inductor carries the load current divided by ``1 - D``); the inner current loop
sets the duty around the ideal duty ``V / (V + v_in)``:

    i_ref = clip(ff + kpv e_v + kiv z_v, 0, i_max),  e_v = V* - V
    d     = V / (V + v_in) + kpi e_i + kii z_i,      e_i = i_ref - i_L

An inner current loop sidesteps the right-half-plane zero of the duty-to-voltage path.
Both integrators use conditional anti-windup.
"""

import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractController,
    Bound,
    conditional_integral,
    gain,
    nominal_value,
)


class CascadedPIBuckBoost(AbstractController):
    kpv: jnp.ndarray  # A/V
    kiv: jnp.ndarray  # A/(V s)
    kpi: jnp.ndarray  # 1/A
    kii: jnp.ndarray  # 1/(A s)
    r_nom: float = eqx.field(static=True, default=50.0)
    i_max: float = eqx.field(static=True, default=10.0)
    duty_min: float = eqx.field(static=True, default=0.0)
    duty_max: float = eqx.field(static=True, default=0.9)
    applies_to = ("BuckBoostAveraged", "BuckBoostSwitched")

    def bounds(self):
        return {
            "kpv": Bound(1e-2, 20.0, log=True, unit="A/V"),
            "kiv": Bound(0.1, 1e4, log=True, unit="A/(V s)"),
            "kpi": Bound(1e-3, 1.0, log=True, unit="1/A"),
            "kii": Bound(0.1, 1e4, log=True, unit="1/(A s)"),
        }

    @classmethod
    def default(cls, nominal):
        n = "CascadedPIBuckBoost"
        r, vin, vref = (
            nominal_value(nominal, k, n) for k in ("load_resistance", "input_voltage", "reference")
        )
        mag = abs(vref)
        return cls(
            kpv=gain(0.5),
            kiv=gain(50.0),
            kpi=gain(0.05),
            kii=gain(20.0),
            r_nom=r,
            i_max=4.0 * mag * (mag + vin) / (r * vin),
            duty_min=nominal_value(nominal, "duty_min", n),
            duty_max=nominal_value(nominal, "duty_max", n),
        )

    def init_state(self, meas, ref):
        z = jnp.zeros_like(ref)
        return {"zv": z, "zi": z}

    def __call__(self, meas, ref, state, dt):
        v, i_l, v_in = -meas["v_out"], meas["i_L"], meas["v_in"]
        target = -ref
        ev = target - v
        ff = target * (target + v_in) / (self.r_nom * v_in)
        i_unc = ff + self.kpv * ev + self.kiv * state["zv"]
        i_ref = jnp.clip(i_unc, 0.0, self.i_max)
        zv = conditional_integral(state["zv"], ev, dt, i_unc, 0.0, self.i_max)
        ei = i_ref - i_l
        v_pos = jnp.maximum(v, 0.0)
        u = v_pos / (v_pos + v_in) + self.kpi * ei + self.kii * state["zi"]
        zi = conditional_integral(state["zi"], ei, dt, u, self.duty_min, self.duty_max)
        return u, {"zv": zv, "zi": zi}
