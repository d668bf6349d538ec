"""Integrators for one control-period segment of a plant's vector field.

Both integrate ``dx/dt = f(x)`` over a duration ``h`` (traced; it may be zero). The
fast path is fixed-step RK4 written out inside the simulator's ``lax.scan``; the
reference is any diffrax solver, adaptive or fixed-step. Time is rescaled to
``s in [0, 1]`` (``dx/ds = h f(x)``) so a zero-length PWM interval costs nothing
special and adaptive solvers see a fixed interval.
"""

import abc
from collections.abc import Callable
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp

if TYPE_CHECKING:
    import diffrax

VectorField = Callable[[jax.Array], jax.Array]


class AbstractIntegrator(eqx.Module):
    @abc.abstractmethod
    def integrate(self, f: VectorField, x: jax.Array, h: jax.Array) -> jax.Array:
        """State after integrating ``f`` from ``x`` for duration ``h``."""

    def integrate_checked(self, f: VectorField, x: jax.Array, h: jax.Array):
        """``(state, ok)``: :meth:`integrate` and whether the solve succeeded (a
        fixed-step method always does)."""
        return self.integrate(f, x, h), jnp.asarray(True)


class RK4(AbstractIntegrator):
    """Classical 4th-order Runge-Kutta with ``substeps`` equal steps per segment.

    The stages work on the state's components as separate arrays (the vector is
    split once and stacked once per step): under ``vmap`` this keeps the particle
    axis innermost in memory and XLA vectorises the stages across particles (with
    ``[particles, states]`` arrays in the stages the paper case ran 3x slower).
    Several substeps run in a ``lax.fori_loop``, not unrolled: unrolled, XLA's fusion
    regenerated earlier steps inside later ones and the cost grew exponentially with
    the step count (measured 100x at two steps).
    """

    substeps: int = eqx.field(static=True, default=1)

    def integrate(self, f, x, h):
        n = x.shape[-1]

        def g(parts):
            k = f(jnp.stack(parts))
            return [k[i] for i in range(n)]

        def axpy(a, ks, xs):
            return [xi + a * ki for xi, ki in zip(xs, ks)]

        dt = h / self.substeps

        def step(xs):
            k1 = g(xs)
            k2 = g(axpy(0.5 * dt, k1, xs))
            k3 = g(axpy(0.5 * dt, k2, xs))
            k4 = g(axpy(dt, k3, xs))
            return [
                xi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d)
                for xi, a, b, c, d in zip(xs, k1, k2, k3, k4)
            ]

        xs = [x[i] for i in range(n)]
        xs = jax.lax.fori_loop(0, self.substeps, lambda _, xs: step(xs), xs)
        return jnp.stack(xs)


def _diffrax():
    import diffrax

    return diffrax


class Diffrax(AbstractIntegrator):
    """A diffrax solve per segment: adaptive when ``rtol`` is given, else fixed-step.

    Example (tight-tolerance reference for verifying finalists, best in float64)::

        Diffrax(solver=diffrax.Dopri8(), rtol=1e-9, atol=1e-9)
    """

    # (diffrax is imported where a reference solve is built: importing it costs each
    # candidate worker ~0.8 s, and most attempts never solve a reference)
    solver: "diffrax.AbstractSolver" = eqx.field(default_factory=lambda: _diffrax().Tsit5())
    rtol: float | None = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-6)
    substeps: int = eqx.field(static=True, default=1)
    max_steps: int = eqx.field(static=True, default=4096)

    def integrate(self, f, x, h):
        return self.integrate_checked(f, x, h)[0]

    def integrate_checked(self, f, x, h):
        """The solve and whether diffrax reports success (``throw=False``: a solve that
        ran out of ``max_steps`` or hit a non-finite value is counted by the simulator
        as a solver failure, not raised from inside the scan)."""
        dfx = _diffrax()
        term = dfx.ODETerm(lambda s, y, args: h * f(y))
        if self.rtol is None:
            controller = dfx.ConstantStepSize()
        else:
            controller = dfx.PIDController(rtol=self.rtol, atol=self.atol)
        sol = dfx.diffeqsolve(
            term,
            self.solver,
            t0=0.0,
            t1=1.0,
            dt0=1.0 / self.substeps,
            y0=x,
            stepsize_controller=controller,
            max_steps=self.max_steps,
            throw=False,
        )
        return sol.ys[-1], sol.result == dfx.RESULTS.successful
