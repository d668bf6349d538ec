"""The search space of a controller: its gains mapped to the unit cube.

PSO and the gradient polish both work on ``z in [0, 1]^d``: coordinate ``i`` maps
linearly (``low + z (high - low)``) or logarithmically
(``exp(log low + z (log high - log low))``) onto gain element ``i``, as declared by
the controller's :class:`~gencontrol_jax.controllers.Bound`. Gains are ravelled
in ``bounds()`` order (``jax.flatten_util.ravel_pytree``), so non-scalar gains work.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ..controllers import AbstractController, check_gains


class ParameterSpace(eqx.Module):
    """Map between a controller's gains and the unit cube (static structure, array bounds)."""

    names: tuple[str, ...] = eqx.field(static=True)
    low: jax.Array
    high: jax.Array
    log: jax.Array

    @classmethod
    def of(cls, controller: AbstractController) -> "ParameterSpace":
        check_gains(controller)
        bounds = controller.bounds()
        names = tuple(bounds)
        lows, highs, logs = [], [], []
        for n in names:
            size = int(np.size(getattr(controller, n)))
            b = bounds[n]
            lows += [b.low] * size
            highs += [b.high] * size
            logs += [b.log] * size
        f = jnp.result_type(float)
        # put on the device from the host (jnp.asarray would compile a conversion)
        low, high, log = (np.asarray(lows, f), np.asarray(highs, f), np.asarray(logs, bool))
        low, high, log = jax.device_put((low, high, log))
        return cls(names=names, low=low, high=high, log=log)

    @property
    def dim(self) -> int:
        return int(self.low.shape[0])

    def values(self, z: jax.Array) -> jax.Array:
        """Physical gain vector for unit-cube point ``z`` (clipped into the cube)."""
        z = jnp.clip(z, 0.0, 1.0)
        lin = self.low + z * (self.high - self.low)
        lo, hi = (
            jnp.log(jnp.where(self.log, self.low, 1.0)),
            jnp.log(jnp.where(self.log, self.high, 1.0)),
        )
        return jnp.where(self.log, jnp.exp(lo + z * (hi - lo)), lin)

    def to_unit(self, values: jax.Array) -> jax.Array:
        lo, hi = (
            jnp.log(jnp.where(self.log, self.low, 1.0)),
            jnp.log(jnp.where(self.log, self.high, 1.0)),
        )
        safe = jnp.where(self.log, jnp.maximum(values, 1e-30), 1.0)
        z = jnp.where(
            self.log, (jnp.log(safe) - lo) / (hi - lo), (values - self.low) / (self.high - self.low)
        )
        return jnp.clip(z, 0.0, 1.0)

    def _gain_tree(self, controller):
        # A list, not a dict: ravel_pytree would sort dict keys ("K" before "kv").
        return [getattr(controller, n) for n in self.names]

    def encode(self, controller: AbstractController) -> jax.Array:
        """Unit-cube point of a controller's current gains."""
        flat, _ = ravel_pytree(self._gain_tree(controller))
        return self.to_unit(flat)

    def decode(self, z: jax.Array, template: AbstractController) -> AbstractController:
        """``template`` with its gains replaced by the point ``z`` (jittable)."""
        tree = self._gain_tree(template)
        _, unravel = ravel_pytree(tree)
        new = unravel(self.values(z).astype(tree[0].dtype))
        return eqx.tree_at(lambda c: [getattr(c, n) for n in self.names], template, new)

    def assign(self, template: AbstractController, gains: dict) -> AbstractController:
        """``template`` with ``gains`` (as :meth:`describe` gives them: host numbers or
        nested lists, by name), each in its gain's dtype and shape: the same bits as
        the gains described (a float32 gain's Python float is its value)."""
        values = [
            jax.device_put(
                np.asarray(gains[n], getattr(template, n).dtype).reshape(
                    np.shape(getattr(template, n))
                )
            )
            for n in self.names
        ]
        return eqx.tree_at(lambda c: [getattr(c, n) for n in self.names], template, values)

    def describe(self, controller: AbstractController) -> dict[str, float | list]:
        """Gains as host numbers (for logs and reports)."""
        return {n: np.asarray(getattr(controller, n)).tolist() for n in self.names}
