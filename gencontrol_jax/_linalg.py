"""Small dense linear algebra in plain ``jnp`` ops (safe inside ``shard_map``)."""

import jax.numpy as jnp


def solve_small(a, b):
    """``a^-1 b`` for stacks of small systems, by Gauss-Jordan elimination with partial
    pivoting written in plain ``jnp`` ops (``a``: ``(..., n, n)``, ``b``: ``(..., n, k)``).

    The hot path uses it instead of ``jnp.linalg.solve``: with the swarm sharded over
    several CPU devices, the LAPACK custom call inside ``shard_map`` deadlocked
    (measured on this project's 2-device CPU set-up); for ``n <= 12`` it is as fast.
    """
    n = a.shape[-1]
    m = jnp.concatenate([a, b.astype(a.dtype)], axis=-1)
    rows = jnp.arange(n)
    for j in range(n):
        p = jnp.argmax(jnp.abs(m[..., j:, j]), axis=-1) + j
        row_p = jnp.take_along_axis(m, p[..., None, None], axis=-2)[..., 0, :]
        row_j = m[..., j, :]
        is_j = (rows == j)[:, None]
        is_p = (rows == p[..., None])[..., None]
        m = jnp.where(is_j, row_p[..., None, :], jnp.where(is_p, row_j[..., None, :], m))
        pivot = m[..., j, j]
        pivot = jnp.where(pivot == 0, jnp.asarray(1e-30, m.dtype), pivot)
        row = m[..., j, :] / pivot[..., None]
        factor = jnp.where(rows == j, 0.0, m[..., :, j])
        m = m - factor[..., :, None] * row[..., None, :]
        m = jnp.where(is_j, row[..., None, :], m)
    return m[..., n:]
