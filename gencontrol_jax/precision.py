"""Numerical precision switch.

Searches run in float32 (JAX's default): fast, and J changes by less than 5e-4
relative against float64 on the paper case. Verification of finalists can run in
float64. JAX fixes the dtype of arrays when they are created, so switch before
building plants, scenarios and controllers::

    import gencontrol_jax as gc
    gc.enable_float64()      # every array created from here on is float64

or set the environment variable ``JAX_ENABLE_X64=1`` before starting Python.
"""

import jax


def enable_float64(enabled: bool = True) -> None:
    """Turn float64 on (or off) for every array created afterwards."""
    jax.config.update("jax_enable_x64", bool(enabled))


def float64_enabled() -> bool:
    """Whether new arrays default to float64."""
    return bool(jax.config.read("jax_enable_x64"))
