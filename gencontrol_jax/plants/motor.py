"""Motor drives: a DC motor speed loop and a PMSM speed loop with field-oriented control.

**DC motor** (separately excited / permanent-magnet, armature-voltage input):

    L di/dt = u - R i - K w,      J dw/dt = K i - B w - T_L

states ``[i, w]`` (A, rad/s), input the armature voltage ``u`` in ``[-V_max, V_max]``,
exogenous the load torque ``T_L`` (N m). The current limit is the drive's: a speed
controller must keep ``|i| <= current_limit`` (it is reported as the peak current).

**PMSM** (dq model in the rotor frame, amplitude-invariant Park transform):

    L_d di_d/dt = v_d - R i_d + p w L_q i_q
    L_q di_q/dt = v_q - R i_q - p w (L_d i_d + psi)
    J dw/dt     = 1.5 p (psi i_q + (L_d - L_q) i_d i_q) - B w - T_L

with the field-oriented current control inside the plant: PI current controllers on
``d`` and ``q`` tuned by pole-zero cancellation to the closed-loop bandwidth
``current_bandwidth`` (``k_p = L w_cc``, ``k_i = R w_cc``), cross-coupling and back-EMF
feedforward, the voltage vector limited to ``V_dc / sqrt(3)`` (the linear range of
space-vector PWM) with conditional anti-windup, ``i_d* = 0``. The designed controller
is the **speed loop**: its input is the q-axis current reference ``i_q*``, bounded by
the current limit ``[-I_max, I_max]``. States ``[i_d, i_q, w, z_d, z_q]``.
"""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_nonnegative, check_positive, concrete
from ._base import Exogenous, Measurement, Physics, PlantCase, array_field
from ._families import AbstractMotorDrive


def _f(v):
    return float(np.ravel(concrete(v))[0])


class DCMotor(AbstractMotorDrive):
    """Permanent-magnet DC motor driven by its armature voltage.

    Example (a 24 V, 100 W class motor)::

        motor = DCMotor(resistance=1.0, inductance=2e-3, torque_constant=0.05,
                        inertia=1e-4, friction=1e-5, voltage_limit=24.0, current_limit=8.0)
    """

    default_case: ClassVar[PlantCase] = PlantCase(
        parameters={
            "resistance": 1.0,
            "inductance": 2e-3,
            "torque_constant": 0.05,
            "inertia": 1e-4,
            "friction": 1e-5,
            "voltage_limit": 24.0,
            "current_limit": 8.0,
        },
        scenario={
            "t_end": 0.4,
            "control_period": 1e-4,
            "reference": 300.0,
            "load_torque": [[0.0, 0.0], [0.2, 0.1]],
        },
        note="a 24 V, 100 W class motor: 0 -> 300 rad/s, then a 0.1 N m load step",
    )

    resistance: jax.Array = array_field()
    inductance: jax.Array = array_field()
    torque_constant: jax.Array = array_field()
    inertia: jax.Array = array_field()
    friction: jax.Array = array_field(default=0.0)
    voltage_limit: float = eqx.field(static=True, default=24.0)
    current_limit: float = eqx.field(static=True, default=10.0)

    state_names = ("armature_current", "speed")
    exogenous_names = ("load_torque",)
    input_name = "armature_voltage"
    output_name = "speed"
    output_unit = "rad/s"
    current_label = "armature current (A)"

    def __check_init__(self):
        n = "DCMotor"
        check_positive(n, "resistance", self.resistance, "ohm")
        check_positive(n, "inductance", self.inductance, "H")
        check_positive(n, "torque_constant", self.torque_constant, "N m/A")
        check_positive(n, "inertia", self.inertia, "kg m^2")
        check_nonnegative(n, "friction", self.friction, "N m s")
        if not (np.isfinite(self.voltage_limit) and self.voltage_limit > 0):
            raise ValueError(f"DCMotor: voltage_limit must be > 0 V, got {self.voltage_limit}")
        if not (np.isfinite(self.current_limit) and self.current_limit > 0):
            raise ValueError(f"DCMotor: current_limit must be > 0 A, got {self.current_limit}")

    def derivative(self, x, v, w):
        i, om = x[0], x[1]
        di = (v - self.resistance * i - self.torque_constant * om) / self.inductance
        dw = (self.torque_constant * i - self.friction * om - w["load_torque"]) / self.inertia
        return jnp.stack([di, dw])

    def segments(self, u, dt):
        return ((jnp.asarray(dt, dtype=jnp.result_type(float)), u),)

    def measure(self, x: jax.Array, w: Exogenous) -> Measurement:
        return {"y": x[1], "omega": x[1], "i": x[0]}

    def physics(self) -> Physics:
        return Physics(
            equations=(
                "L di/dt = u - R i - K omega",
                "J domega/dt = K i - B omega - T_L",
            ),
            states={"i": ("A", "armature current"), "omega": ("rad/s", "shaft speed")},
            measurements={
                "omega": ("rad/s", "shaft speed (the controlled output, also meas['y'])"),
                "i": ("A", "armature current"),
            },
            input=(
                "armature_voltage",
                "V",
                f"saturated to [{-self.voltage_limit:g}, {self.voltage_limit:g}]",
            ),
            exogenous={"load_torque": ("N m", "load torque T_L")},
            notes=(f"Keep |i| <= {self.current_limit:g} A (the drive's current limit).",),
        )

    def current(self, x):
        return x[0]

    def input_bounds(self):
        return (-self.voltage_limit, self.voltage_limit)

    def rest_state(self, w):
        z = jnp.zeros_like(w["load_torque"])
        return jnp.stack([z, z])

    def steady_state(self, speed: float, load_torque: float = 0.0):
        """``(voltage, current)`` that hold ``speed`` (rad/s) against ``load_torque``."""
        k, r, b = _f(self.torque_constant), _f(self.resistance), _f(self.friction)
        i = (b * speed + load_torque) / k
        return r * i + k * speed, i

    def check_operating_point(self, reference, w):
        ref, tl = concrete(reference), concrete(w["load_torque"])
        if ref is None or tl is None:
            return
        u, i = self.steady_state(float(np.max(np.abs(ref))), float(np.max(np.abs(tl))))
        if abs(i) >= self.current_limit:
            raise ValueError(
                f"DCMotor: holding {np.max(np.abs(ref)):g} rad/s against {np.max(tl):g} N m "
                f"needs {i:.3g} A, beyond the current limit {self.current_limit:g} A"
            )
        if abs(u) >= self.voltage_limit:
            raise ValueError(
                f"DCMotor: {np.max(np.abs(ref)):g} rad/s needs {u:.3g} V, beyond the "
                f"voltage limit {self.voltage_limit:g} V"
            )

    def _tf(self):
        k, r, l = _f(self.torque_constant), _f(self.resistance), _f(self.inductance)
        j, b = _f(self.inertia), _f(self.friction)
        return [k], [j * l, j * r + b * l, b * r + k * k]

    def design_values(self) -> dict[str, float]:
        num, den = self._tf()
        poles = np.roots(den)
        w0 = float(np.exp(np.mean(np.log(np.abs(poles)))))
        g = abs(np.polyval(num, 1j * w0) / np.polyval(den, 1j * w0))
        dc = num[0] / den[-1]
        return {
            "plant_gain_at_w0": float(g),
            "w0": w0,
            "plant_sign": 1.0,
            "input_per_output": 1.0 / dc,
            "current_limit": self.current_limit,
            "voltage_limit": self.voltage_limit,
        }

    def describe(self) -> str:
        return (
            f"DCMotor: R = {_f(self.resistance):g} ohm, L = {_f(self.inductance):g} H, "
            f"K = {_f(self.torque_constant):g} N m/A, J = {_f(self.inertia):g} kg m^2, "
            f"B = {_f(self.friction):g} N m s, |u| <= {self.voltage_limit:g} V, "
            f"|i| <= {self.current_limit:g} A"
        )


class PMSM(AbstractMotorDrive):
    """PMSM with field-oriented current control; the input is the q-axis current reference.

    Example (a 400 W servo motor on a 48 V bus)::

        pmsm = PMSM(resistance=0.5, inductance_d=1.2e-3, inductance_q=1.4e-3,
                    flux_linkage=0.02, pole_pairs=4, inertia=5e-5, friction=1e-5,
                    dc_voltage=48.0, current_limit=10.0)
    """

    default_case: ClassVar[PlantCase] = PlantCase(
        parameters={
            "resistance": 0.5,
            "inductance_d": 1.2e-3,
            "inductance_q": 1.4e-3,
            "flux_linkage": 0.02,
            "pole_pairs": 4,
            "inertia": 5e-5,
            "friction": 1e-5,
            "dc_voltage": 48.0,
            "current_limit": 10.0,
            "current_bandwidth": 2000.0,
        },
        scenario={
            "t_end": 0.4,
            "control_period": 1e-4,
            "reference": 300.0,
            "load_torque": [[0.0, 0.0], [0.2, 0.2]],
        },
        note="a 48 V servo PMSM: 0 -> 300 rad/s, then a 0.2 N m load step",
    )

    resistance: jax.Array = array_field()
    inductance_d: jax.Array = array_field()
    inductance_q: jax.Array = array_field()
    flux_linkage: jax.Array = array_field()
    inertia: jax.Array = array_field()
    friction: jax.Array = array_field(default=0.0)
    pole_pairs: float = eqx.field(static=True, default=4.0)
    dc_voltage: float = eqx.field(static=True, default=48.0)
    current_limit: float = eqx.field(static=True, default=10.0)
    current_bandwidth: float = eqx.field(static=True, default=2000.0)  # rad/s

    state_names = ("i_d", "i_q", "speed", "z_d", "z_q")
    exogenous_names = ("load_torque",)
    input_name = "i_q_reference"
    output_name = "speed"
    output_unit = "rad/s"
    current_label = "|i_dq| (A)"

    def __check_init__(self):
        n = "PMSM"
        check_positive(n, "resistance", self.resistance, "ohm")
        check_positive(n, "inductance_d", self.inductance_d, "H")
        check_positive(n, "inductance_q", self.inductance_q, "H")
        check_positive(n, "flux_linkage", self.flux_linkage, "Wb")
        check_positive(n, "inertia", self.inertia, "kg m^2")
        check_nonnegative(n, "friction", self.friction, "N m s")
        for name, unit in (
            ("pole_pairs", ""),
            ("dc_voltage", "V"),
            ("current_limit", "A"),
            ("current_bandwidth", "rad/s"),
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"PMSM: {name} must be > 0 {unit}, got {v}".replace("  ", " "))

    def derivative(self, x, v, w):
        i_d, i_q, om, z_d, z_q = (x[k] for k in range(5))
        we = self.pole_pairs * om
        ld, lq, r = self.inductance_d, self.inductance_q, self.resistance
        wcc = self.current_bandwidth
        i_q_ref = v
        e_d, e_q = -i_d, i_q_ref - i_q
        # PI (pole-zero cancellation) + decoupling / back-EMF feedforward
        vd_u = ld * wcc * e_d + r * wcc * z_d - we * lq * i_q
        vq_u = lq * wcc * e_q + r * wcc * z_q + we * (ld * i_d + self.flux_linkage)
        v_max = self.dc_voltage / np.sqrt(3.0)
        mag = jnp.sqrt(vd_u * vd_u + vq_u * vq_u)
        scale = jnp.minimum(1.0, v_max / jnp.maximum(mag, 1e-9))
        vd, vq = vd_u * scale, vq_u * scale
        limited = scale < 1.0
        # conditional anti-windup: hold the integrators while the voltage is limited
        dz_d = jnp.where(limited & (e_d * vd_u > 0), 0.0, e_d)
        dz_q = jnp.where(limited & (e_q * vq_u > 0), 0.0, e_q)
        di_d = (vd - r * i_d + we * lq * i_q) / ld
        di_q = (vq - r * i_q - we * (ld * i_d + self.flux_linkage)) / lq
        torque = 1.5 * self.pole_pairs * (self.flux_linkage * i_q + (ld - lq) * i_d * i_q)
        dom = (torque - self.friction * om - w["load_torque"]) / self.inertia
        return jnp.stack([di_d, di_q, dom, dz_d, dz_q])

    def segments(self, u, dt):
        return ((jnp.asarray(dt, dtype=jnp.result_type(float)), u),)

    def measure(self, x: jax.Array, w: Exogenous) -> Measurement:
        return {"y": x[2], "omega": x[2], "i_d": x[0], "i_q": x[1]}

    def physics(self) -> Physics:
        return Physics(
            equations=(
                "L_d di_d/dt = v_d - R i_d + p omega L_q i_q",
                "L_q di_q/dt = v_q - R i_q - p omega (L_d i_d + psi)",
                "J domega/dt = 1.5 p (psi i_q + (L_d - L_q) i_d i_q) - B omega - T_L",
                "v_d, v_q: PI current loops inside the plant (bandwidth "
                f"{self.current_bandwidth:g} rad/s, i_d* = 0), limited to V_dc / sqrt(3)",
            ),
            states={
                "i_d": ("A", "d-axis current"),
                "i_q": ("A", "q-axis current"),
                "omega": ("rad/s", "mechanical speed"),
                "z_d": ("A s", "d current-loop integrator"),
                "z_q": ("A s", "q current-loop integrator"),
            },
            measurements={
                "omega": ("rad/s", "speed (the controlled output, also meas['y'])"),
                "i_d": ("A", "d-axis current"),
                "i_q": ("A", "q-axis current"),
            },
            input=("i_q_reference", "A", "the q-axis current command of the speed loop"),
            exogenous={"load_torque": ("N m", "load torque T_L")},
        )

    def current(self, x):
        return jnp.sqrt(x[0] * x[0] + x[1] * x[1])

    def input_bounds(self):
        return (-self.current_limit, self.current_limit)

    def rest_state(self, w):
        z = jnp.zeros_like(w["load_torque"])
        return jnp.stack([z] * 5)

    def torque_constant(self) -> float:
        """``1.5 p psi`` (N m/A) with ``i_d = 0``."""
        return 1.5 * self.pole_pairs * _f(self.flux_linkage)

    def steady_state(self, speed: float, load_torque: float = 0.0):
        """``(i_q, v_d, v_q)`` that hold ``speed`` (rad/s) with ``i_d = 0``."""
        i_q = (_f(self.friction) * speed + load_torque) / self.torque_constant()
        we = self.pole_pairs * speed
        v_d = -we * _f(self.inductance_q) * i_q
        v_q = _f(self.resistance) * i_q + we * _f(self.flux_linkage)
        return i_q, v_d, v_q

    def check_operating_point(self, reference, w):
        ref, tl = concrete(reference), concrete(w["load_torque"])
        if ref is None or tl is None:
            return
        speed, load = float(np.max(np.abs(ref))), float(np.max(np.abs(tl)))
        i_q, v_d, v_q = self.steady_state(speed, load)
        if abs(i_q) >= self.current_limit:
            raise ValueError(
                f"PMSM: holding {speed:g} rad/s against {load:g} N m needs i_q = {i_q:.3g} A, "
                f"beyond the current limit {self.current_limit:g} A"
            )
        if np.hypot(v_d, v_q) >= self.dc_voltage / np.sqrt(3.0):
            raise ValueError(
                f"PMSM: {speed:g} rad/s needs a {np.hypot(v_d, v_q):.3g} V voltage vector, "
                f"beyond V_dc / sqrt(3) = {self.dc_voltage / np.sqrt(3.0):.3g} V "
                "(field weakening is not modelled)"
            )

    def design_values(self) -> dict[str, float]:
        # speed loop seen by the speed controller: k_t / (J s + B) behind the current
        # loop 1 / (1 + s / w_cc); w0 a decade below the current-loop bandwidth
        kt, j, b = self.torque_constant(), _f(self.inertia), _f(self.friction)
        w0 = self.current_bandwidth / 10.0
        s = 1j * w0
        g = abs(kt / (j * s + b) / (1.0 + s / self.current_bandwidth))
        return {
            "plant_gain_at_w0": float(g),
            "w0": float(w0),
            "plant_sign": 1.0,
            "input_per_output": float(b / kt) if b > 0 else float(1.0 / g),
            "current_limit": self.current_limit,
        }

    def describe(self) -> str:
        return (
            f"PMSM (FOC current loops at {self.current_bandwidth:g} rad/s): "
            f"R = {_f(self.resistance):g} ohm, L_d = {_f(self.inductance_d):g} H, "
            f"L_q = {_f(self.inductance_q):g} H, psi = {_f(self.flux_linkage):g} Wb, "
            f"p = {self.pole_pairs:g}, J = {_f(self.inertia):g} kg m^2, "
            f"B = {_f(self.friction):g} N m s, V_dc = {self.dc_voltage:g} V, "
            f"|i_q*| <= {self.current_limit:g} A"
        )
