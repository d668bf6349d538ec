"""The controller interface, gain bounds and the helpers controller code may use.

A controller is an ``eqx.Module``. Its **gains** are floating-array fields, each
declared in :meth:`AbstractController.bounds` with ``(low, high)`` and a search
scale (log or linear); they are what PSO tunes. Everything else is structure:
static fields (``eqx.field(static=True)``) such as nominal plant values or current
limits. Controllers are pure: ``init_state`` builds the internal state from the
first sample, ``__call__`` maps ``(measurement, reference, state, dt)`` to
``(input, new_state)``. A batch of gain pytrees is therefore a swarm.

This module is the public surface that generated controller code imports::

    from gencontrol_jax.controllers.base import AbstractController, Bound, sat
"""

import abc
import dataclasses
import enum
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import concrete
from ..plants import (
    AbstractBoost,
    AbstractBuck,
    AbstractBuckBoost,
    AbstractConverter,
    AbstractLTI,
    AbstractMotorDrive,
    AbstractPlant,
    DCMotor,
    Topology,
)

__all__ = [
    "AbstractBoost",
    "AbstractBuck",
    "AbstractBuckBoost",
    "AbstractConverter",
    "AbstractLTI",
    "AbstractMotorDrive",
    "AbstractPlant",
    "DCMotor",
    "Topology",
]

Measurement = dict[str, jax.Array]


class Bound(NamedTuple):
    """Search range of one gain: ``low <= value <= high``; ``log`` searches log-space."""

    low: float
    high: float
    log: bool = False
    unit: str = ""


def gain(value) -> jax.Array:
    """Store a gain as a floating JAX array (a Python float would be static)."""
    dtype = jnp.result_type(float)
    if isinstance(value, (int, float, np.ndarray, np.generic)):
        # converted on the host, then put on the device: no conversion program to compile
        # (a fresh worker would compile one for its candidate's first gain)
        return jax.device_put(np.asarray(value, dtype=dtype))  # (jnp.asarray compiles a copy)
    return jnp.asarray(value, dtype=dtype)


class Structure(enum.StrEnum):
    """The kind of control law a template is (what the rule policy moves between)."""

    OPEN_LOOP = "open loop"
    VOLTAGE_MODE = "voltage mode"  # one loop from the output error to the input
    CURRENT_MODE = "current mode"  # an inner current loop under an outer loop
    SLIDING_MODE = "sliding mode"
    LINEAR = "linear"  # PI/PID/lead-lag on a linear plant or drive
    OTHER = "other"


class AbstractController(eqx.Module):
    """Base of every controller (templates and generated code alike).

    ``family`` is the plant family the controller is written for (a class from
    :mod:`gencontrol_jax.plants`): it applies to every plant that is an instance of it.
    """

    family: ClassVar[type[AbstractPlant] | tuple[type[AbstractPlant], ...]] = AbstractPlant
    structure: ClassVar[Structure] = Structure.OTHER

    @classmethod
    def fits(cls, plant: AbstractPlant | type[AbstractPlant]) -> bool:
        """Is this controller written for ``plant`` (an instance or a plant class)?"""
        kind = plant if isinstance(plant, type) else type(plant)
        return issubclass(kind, cls.family)

    @classmethod
    @abc.abstractmethod
    def default(cls, nominal: dict) -> "AbstractController":
        """An instance for the case whose nominal values are ``nominal`` (plant
        parameters, reference, input, ...: ``gencontrol_jax.nominal_values``): gains at a
        sensible start, from which the swarm's search space and scale are taken."""

    @abc.abstractmethod
    def bounds(self) -> dict[str, Bound]:
        """``{gain_name: Bound}`` for every tunable gain field."""

    @abc.abstractmethod
    def init_state(self, meas: Measurement, ref: jax.Array) -> Any:
        """Internal state (a pytree of arrays) before the first control period."""

    @abc.abstractmethod
    def __call__(self, meas: Measurement, ref: jax.Array, state: Any, dt: float):
        """One control period: returns ``(u, new_state)`` with ``u`` a scalar."""

    def gains(self) -> dict[str, jax.Array]:
        return {name: getattr(self, name) for name in self.bounds()}

    def __check_init__(self):
        check_gains(self)


def check_gains(controller: AbstractController) -> None:
    """Raise ``ValueError`` naming the field for bad bounds or out-of-range gains."""
    name = type(controller).__name__
    bounds = controller.bounds()
    field_names = {f.name for f in dataclasses.fields(controller)}
    if not isinstance(bounds, dict) or not bounds:
        raise ValueError(f"{name}: bounds() must return a non-empty dict of Bound")
    for field, b in bounds.items():
        if not isinstance(b, Bound):
            raise ValueError(f"{name}: bounds()['{field}'] must be a Bound, got {b!r}")
        if not (np.isfinite(b.low) and np.isfinite(b.high)):
            raise ValueError(f"{name}: bound of '{field}' must be finite, got {b.low}..{b.high}")
        if not b.low < b.high:
            raise ValueError(
                f"{name}: bound of '{field}' has low > high (or equal): {b.low:g} >= {b.high:g}"
            )
        if b.log and b.low <= 0:
            raise ValueError(f"{name}: log-scale bound of '{field}' needs low > 0, got {b.low:g}")
        if field not in field_names:
            raise ValueError(f"{name}: bounds() names '{field}', which is not a field")
        value = getattr(controller, field)
        if not eqx.is_inexact_array(value):
            raise ValueError(
                f"{name}: gain '{field}' must be a floating JAX array (use gain(...)), "
                f"got {type(value).__name__}"
            )
        arr = concrete(value)
        if arr is not None:
            tol = 1e-6 * max(abs(b.low), abs(b.high))
            if np.any(arr < b.low - tol) or np.any(arr > b.high + tol):
                raise ValueError(
                    f"{name}: gain '{field}' = {arr.squeeze()} is outside its bounds "
                    f"[{b.low:g}, {b.high:g}]"
                )
    for field in field_names:
        value = getattr(controller, field)
        if eqx.is_inexact_array(value) and field not in bounds:
            raise ValueError(
                f"{name}: array field '{field}' has no bound; declare it in bounds() "
                "or make it a static Python float"
            )


def nominal_value(nominal: dict, key: str, owner: str) -> float:
    try:
        return float(nominal[key])
    except KeyError:
        raise ValueError(
            f"{owner} needs the nominal value '{key}'; the plant/scenario provides "
            f"{sorted(nominal)}"
        ) from None


# --- helpers for controller code ------------------------------------------------------


def sat(x):
    """Saturation ``clip(x, -1, 1)``: the boundary-layer replacement for ``sign``."""
    return jnp.clip(x, -1.0, 1.0)


def conditional_integral(z, e, dt, u_unclipped, lo, hi):
    """Integrator with anti-windup by conditional integration.

    ``z + e * dt``, except that it stops integrating while the unclipped output is
    beyond a limit and ``e`` would push it further (positive gain assumed).
    """
    pushing = ((u_unclipped > hi) & (e > 0)) | ((u_unclipped < lo) & (e < 0))
    return jnp.where(pushing, z, z + e * dt)


def boost_equivalent_duty(v_in, v_out):
    """Ideal boost duty that holds the inductor current: ``1 - v_in / v_out``."""
    return Topology.BOOST.ideal_duty(v_in, v_out)


# --- converter topology (the feed-forward of every converter template) -----------------


def topology_of(nominal: dict, owner: str = "controller") -> Topology:
    """The converter topology of the plant the nominal values describe."""
    try:
        return Topology(nominal["topology"])
    except (KeyError, ValueError):
        raise ValueError(
            f"{owner} is written for DC-DC converters; the nominal values name no converter "
            f"topology (got {nominal.get('topology')!r})"
        ) from None


def polarity(topology: Topology) -> float:
    """Sign of the converter's output voltage (-1 for the inverting buck-boost)."""
    return topology.polarity


def ideal_duty(topology: Topology, v_in, v):
    """The duty that holds output magnitude ``v`` from ``v_in`` (CCM, lossless)."""
    return topology.ideal_duty(v_in, v)


def inductor_current(topology: Topology, v_in, v, load_resistance):
    """The DC inductor current that feeds output magnitude ``v`` into a load."""
    return topology.inductor_current(v_in, v, load_resistance)


def right_half_plane_zero(topology: Topology) -> bool:
    """Does the duty-to-output path have a right-half-plane zero (boost, buck-boost)?"""
    return topology is not Topology.BUCK


# --- discretisation of continuous-time sections (Tustin) ------------------------------


def tustin_section(b1, b0, a0, dt):
    """Tustin (bilinear, no prewarp) coefficients of ``H(s) = (b1 s + b0) / (s + a0)``.

    Returns ``(beta0, beta1, alpha1)`` of ``H(z) = (beta0 + beta1 z^-1) / (1 + alpha1 z^-1)``,
    from ``s = (2 / dt) (z - 1) / (z + 1)``. Run it with :func:`section_step`.
    """
    c = 2.0 / dt
    den = c + a0
    return (c * b1 + b0) / den, (b0 - c * b1) / den, (a0 - c) / den


def section_step(coeffs, state, x):
    """One sample of a first-order section in transposed direct form II.

    ``coeffs`` from :func:`tustin_section`; returns ``(y, new_state)`` with
    ``y = beta0 x + state`` and ``new_state = beta1 x - alpha1 y``.
    """
    beta0, beta1, alpha1 = coeffs
    y = beta0 * x + state
    return y, beta1 * x - alpha1 * y


def tustin_integral(z, e, e_prev, dt):
    """Trapezoidal (Tustin) integral update ``z + dt (e + e_prev) / 2``."""
    return z + 0.5 * dt * (e + e_prev)


def freeze_if_pushing(z_new, z, u_unclipped, direction, lo, hi):
    """Anti-windup: keep ``z`` while the unclipped output is beyond a limit and the
    integrator (whose effect on the output has sign ``direction``) would push it
    further; otherwise take ``z_new``."""
    push = direction * (z_new - z)
    frozen = ((u_unclipped > hi) & (push > 0)) | ((u_unclipped < lo) & (push < 0))
    return jnp.where(frozen, z, z_new)


def pid_transfer_functions(k, wi, wd, n_filter, b=1.0):
    """``(C, F)`` of a PID with a filtered derivative on the measurement,
    ``u = k (b r - y + wi / s (r - y) - N s / (s + N wd) y)``, as coefficient arrays:
    ``C = k (1 + wi / s + N s / (s + N wd))`` over ``s (s + N wd)`` and the setpoint
    filter ``F = (b s + wi)(s + N wd) / (C's numerator / k)``."""
    nwd = n_filter * wd
    one = jnp.ones_like(nwd)
    num = jnp.stack([(1.0 + n_filter) * one, nwd + wi, wi * nwd])
    c = (k * num, jnp.stack([one, nwd, jnp.zeros_like(nwd)]))
    f = (jnp.polymul(jnp.stack([b * one, wi * one]), jnp.stack([one, nwd])), num)
    return c, f


def linear_design_scales(nominal: dict, owner: str) -> dict[str, float]:
    """The static fields a plant-scaled linear template needs, from the nominal values.

    ``k_scale = 1 / |G(j w0)|`` (gains are searched around it), ``w0`` (corner
    frequencies are searched around it), the stabilising feedback ``sign`` and the
    input limits ``u_min``, ``u_max`` (for anti-windup).
    """
    return {
        "k_scale": 1.0 / nominal_value(nominal, "plant_gain_at_w0", owner),
        "w0": nominal_value(nominal, "w0", owner),
        "sign": nominal_value(nominal, "plant_sign", owner),
        "u_min": nominal_value(nominal, "input_min", owner),
        "u_max": nominal_value(nominal, "input_max", owner),
    }


def _tustin_states(a, b, x, e, e_prev, dt):
    """Trapezoidal update of ``x' = a x + b e`` over one period (Tustin exactly)."""
    n = a.shape[0]
    if n == 0:
        return x
    from .._linalg import solve_small

    eye = jnp.eye(n, dtype=a.dtype)
    rhs = (eye + 0.5 * dt * a) @ x + 0.5 * dt * b * (e + e_prev)
    return solve_small(eye - 0.5 * dt * a, rhs[:, None])[:, 0]


class AbstractContinuous(AbstractController):
    """A linear controller given by continuous transfer functions,
    ``u = C(s) (F(s) r - y)`` (``F = 1``: unity feedback).

    Subclasses define :meth:`feedback` (``C``, the plant's feedback sign included) and
    optionally :meth:`prefilter` (``F``) as descending coefficient arrays of the gains,
    both proper. The library judges such a controller in continuous time
    (:mod:`gencontrol_jax.lti`) and exports it with :meth:`transfer_functions`. The
    discrete law below is the Tustin (bilinear) discretisation of ``C`` and ``F`` from
    rest, with conditional anti-windup against static fields ``u_min``/``u_max`` if it
    has them (the controller state is held while the output is beyond a limit and the
    update would push it further); a template may write its
    own ``__call__`` as long as it is the Tustin discretisation of the same ``C``, ``F``.
    """

    structure: ClassVar[Structure] = Structure.LINEAR

    @abc.abstractmethod
    def feedback(self) -> tuple[jax.Array, jax.Array]:
        """``(num, den)`` of ``C(s)``, descending powers of ``s``."""

    def prefilter(self) -> tuple[jax.Array, jax.Array]:
        """``(num, den)`` of the setpoint filter ``F(s)`` (default 1)."""
        one = jnp.ones(1, jnp.result_type(float))
        return one, one

    def transfer_functions(self, dt: float | None = None):
        """:class:`~gencontrol_jax.lti.export.TransferFunctions`: ``C(s)``, ``F(s)`` and,
        with a control period ``dt``, the Tustin ``C(z)``, ``F(z)`` the discrete law runs."""
        from ..lti.export import TransferFunctions

        c = tuple(np.asarray(v, float) for v in self.feedback())
        f = tuple(np.asarray(v, float) for v in self.prefilter())
        return TransferFunctions.of(c, f, dt)

    def to_control(self, dt: float | None = None):
        """The transfer functions as python-control objects (see ``TransferFunctions``)."""
        return self.transfer_functions(dt).to_control()

    def _sections(self):
        from ..lti.systems import realise

        return realise(*self.feedback()), realise(*self.prefilter())

    def init_state(self, meas, ref):
        (ac, _, _, _), (af, _, _, _) = self._sections()
        z = jnp.zeros_like(ref)
        return {
            "xc": jnp.zeros(ac.shape[0], z.dtype),
            "xf": jnp.zeros(af.shape[0], z.dtype),
            "e_prev": z,
            "r_prev": z,
        }

    def __call__(self, meas, ref, state, dt):
        (ac, bc, cc, dc), (af, bf, cf, df) = self._sections()
        xf = _tustin_states(af, bf, state["xf"], ref, state["r_prev"], dt)
        e = jnp.dot(cf, xf) + df * ref - meas["y"]
        xc_new = _tustin_states(ac, bc, state["xc"], e, state["e_prev"], dt)
        u_new = jnp.dot(cc, xc_new) + dc * e
        push = jnp.dot(cc, xc_new - state["xc"])
        lo, hi = getattr(self, "u_min", -np.inf), getattr(self, "u_max", np.inf)
        frozen = ((u_new > hi) & (push > 0)) | ((u_new < lo) & (push < 0))
        xc = jnp.where(frozen, state["xc"], xc_new)
        u = jnp.dot(cc, xc) + dc * e
        return u, {"xc": xc, "xf": xf, "e_prev": e, "r_prev": ref}
