"""The plant interface shared by every model in the zoo."""

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

Measurement = dict[str, jax.Array]
Exogenous = dict[str, jax.Array]


class AbstractPlant(eqx.Module):
    """A continuous-time plant driven by a zero-order-held control input.

    Physical parameters are array fields in SI units, so a batch of plants (for
    instance Monte Carlo draws of L and C) is the same type with a leading axis.
    The exogenous signals ``w`` (load resistance, input voltage, load torque, ...)
    come from the scenario's schedules, keyed by the names in ``exogenous_names``.

    One vector field, :meth:`derivative`, is used by every integrator: the fast
    fixed-step RK4 of the hot path and the diffrax reference solves. Over one
    control period the held input ``u`` is applied as a sequence of
    :meth:`segments`, each a ``(duration, v)`` pair integrated with
    ``derivative(x, v, w)``: an averaged model has one segment with ``v = u``; a
    switched converter has an on-interval and an off-interval with ``v`` the switch
    state, so its PWM edges fall exactly where the duty puts them.
    """

    state_names: ClassVar[tuple[str, ...]]
    exogenous_names: ClassVar[tuple[str, ...]]
    input_name: ClassVar[str]
    output_name: ClassVar[str]
    output_unit: ClassVar[str] = ""  # the unit of y, for absolute settling bands
    current_label: ClassVar[str] = "current"  # what `current` is, for plots

    @abc.abstractmethod
    def derivative(self, x: jax.Array, v: jax.Array, w: Exogenous) -> jax.Array:
        """State derivative dx/dt for state ``x``, segment input ``v``, signals ``w``."""

    @abc.abstractmethod
    def segments(self, u: jax.Array, dt: float) -> tuple[tuple[jax.Array, jax.Array], ...]:
        """Split one control period of held input ``u`` into ``(duration, v)`` pieces."""

    @abc.abstractmethod
    def measure(self, x: jax.Array, w: Exogenous) -> Measurement:
        """What a controller may see at a sampling instant (always includes ``"y"``)."""

    @abc.abstractmethod
    def current(self, x: jax.Array) -> jax.Array:
        """The quantity whose peak is reported as ``peak_current`` (A, or plant unit)."""

    @abc.abstractmethod
    def input_bounds(self) -> tuple[float, float]:
        """Actuator limits on the control input (the duty saturates here)."""

    @abc.abstractmethod
    def check_operating_point(self, reference: float, w: Exogenous) -> None:
        """Raise ``ValueError`` if the reference cannot be reached with signals ``w``."""

    @abc.abstractmethod
    def rest_state(self, w: Exogenous) -> jax.Array:
        """The state the plant rests in with zero input under signals ``w``."""

    @abc.abstractmethod
    def describe(self) -> str:
        """A short human-readable description with parameter values (for reports/prompts)."""

    def project(self, x: jax.Array) -> jax.Array:
        """Map a state back onto its physical domain after a step (identity by default)."""
        return x

    def input_delay(self) -> float:
        """Dead time (s) between the held input and the plant (0 by default).

        The simulator applies it exactly as a buffer of past control periods, with a
        fractional remainder split inside the period (no Pade approximation).
        """
        return 0.0

    def latch(self, x: jax.Array, u: jax.Array) -> jax.Array:
        """Record the input just applied at the end of a period (identity by default).

        A plant whose output has direct feedthrough keeps the last input in its
        state here, so that ``measure`` sees ``y = C x + D u`` of the held input.
        """
        return x

    def design_values(self) -> dict[str, float]:
        """Extra scalars a controller template may scale its gains with (optional)."""
        return {}

    def output(self, x: jax.Array, w: Exogenous) -> jax.Array:
        """The controlled output ``y`` (defaults to ``measure(x, w)["y"]``)."""
        return self.measure(x, w)["y"]


def array_field(**kwargs):
    """A plant/controller parameter stored as a floating JAX array (tunable, batchable)."""
    return eqx.field(converter=lambda v: jnp.asarray(v, dtype=jnp.result_type(float)), **kwargs)
