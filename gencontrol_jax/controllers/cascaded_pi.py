"""Cascaded PI, average current mode (Dixon, Unitrode U-140, 1990), any converter.

On output magnitudes (``V = polarity v_out``, ``V* = polarity ref``; -1 for the
inverting buck-boost). The outer voltage loop sets the inductor-current reference
around the topology's DC inductor current at the reference (the load feed-forward,
``V*^2 / (R v_in)`` for a boost, ``V* / R`` for a buck, ``V* (V* + v_in) / (R v_in)``
for a buck-boost); the inner current loop sets the duty around the topology's ideal
duty at the measured output:

    i_ref = clip(i_ff(v_in, V*) + kpv e_v + kiv z_v, 0, i_max),  e_v = V* - V
    d     = d_ideal(v_in, V) + kpi e_i + kii z_i,                e_i = i_ref - i_L

A fast inner current loop sidesteps the right-half-plane zero of the duty-to-voltage
path of a boost or buck-boost. Both integrators use conditional anti-windup.
"""

import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import (
    AbstractController,
    AbstractConverter,
    Bound,
    Structure,
    Topology,
    conditional_integral,
    gain,
    ideal_duty,
    inductor_current,
    nominal_value,
    polarity,
    topology_of,
)


class CascadedPI(AbstractController):
    kpv: jnp.ndarray  # A/V
    kiv: jnp.ndarray  # A/(V s)
    kpi: jnp.ndarray  # 1/A
    kii: jnp.ndarray  # 1/(A s)
    topology: Topology = eqx.field(static=True)
    r_nom: float = eqx.field(static=True, default=50.0)
    i_max: float = eqx.field(static=True, default=16.0)
    duty_min: float = eqx.field(static=True, default=0.0)
    duty_max: float = eqx.field(static=True, default=0.95)
    family = AbstractConverter
    structure = Structure.CURRENT_MODE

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
        topology = topology_of(nominal, n)
        mag = abs(vref)
        return cls(
            kpv=gain(1.0),
            kiv=gain(100.0),
            kpi=gain(0.05),
            kii=gain(20.0),
            topology=topology,
            r_nom=r,
            i_max=4.0 * float(inductor_current(topology, vin, mag, r)),
            duty_min=nominal_value(nominal, "duty_min", n),
            duty_max=nominal_value(nominal, "duty_max", n),
        )

    def init_state(self, meas, ref):
        z = jnp.zeros_like(ref)
        return {"zv": z, "zi": z}

    def __call__(self, meas, ref, state, dt):
        sign = polarity(self.topology)
        v, target = sign * meas["v_out"], sign * ref
        i_l, v_in = meas["i_L"], meas["v_in"]
        ev = target - v
        i_ff = inductor_current(self.topology, v_in, target, self.r_nom)
        i_unc = i_ff + self.kpv * ev + self.kiv * state["zv"]
        i_ref = jnp.clip(i_unc, 0.0, self.i_max)
        zv = conditional_integral(state["zv"], ev, dt, i_unc, 0.0, self.i_max)
        ei = i_ref - i_l
        u = ideal_duty(self.topology, v_in, v) + self.kpi * ei + self.kii * state["zi"]
        zi = conditional_integral(state["zi"], ei, dt, u, self.duty_min, self.duty_max)
        return u, {"zv": zv, "zi": zi}
