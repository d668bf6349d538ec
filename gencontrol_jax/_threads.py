"""Work handed to another thread under the calling thread's JAX settings."""

import jax


def with_this_threads_jax_settings(fn):
    """``fn`` run in another thread under the JAX settings of the calling one: JAX's
    context managers (``jax.enable_x64``, ``jax.default_device``,
    ``jax.default_matmul_precision``) hold for the thread that entered them only."""
    x64 = jax.config.jax_enable_x64
    device = jax.config.jax_default_device
    precision = jax.config.jax_default_matmul_precision

    def run(*args):
        with (
            jax.enable_x64(x64),
            jax.default_device(device),
            jax.default_matmul_precision(precision),
        ):
            return fn(*args)

    return run
