"""State-space pieces of a continuous single-loop system, in ``jnp`` (traceable).

Everything here works on coefficient arrays of static length, so a swarm of
controllers (one coefficient vector per particle) goes through ``jax.vmap``:

- :func:`realise`: a proper ``num(s) / den(s)`` in controllable canonical form;
- :func:`pade`: the ``[n/n]`` Pade approximant of a dead time ``exp(-tau s)`` (numpy);
- :class:`PlantModel`: a plant with its dead time as a Pade section (time domain) and
  its exact frequency response (frequency domain), in float64 numpy;
- :func:`closed_loop`: the loop ``u = C(s) (F(s) r - y)`` around a plant, as one
  state-space model with outputs ``y`` and ``u``.
"""

from dataclasses import dataclass
from math import factorial

import jax.numpy as jnp
import numpy as np


def realise(num, den, xp=jnp):
    """``(A, B, C, D)`` of ``num / den`` in controllable canonical form.

    ``num`` and ``den`` are descending coefficient arrays with ``len(num) <= len(den)``
    (a proper transfer function) and ``den[0] != 0``; ``B`` and ``C`` are vectors and
    ``D`` a scalar. A static gain (``len(den) == 1``) gives zero-size ``A``, ``B``, ``C``.
    """
    num, den = xp.asarray(num), xp.asarray(den)
    n = den.shape[-1] - 1
    if num.shape[-1] > n + 1:
        raise ValueError(
            f"realise: improper transfer function (numerator order {num.shape[-1] - 1} > "
            f"denominator order {n})"
        )
    num = xp.concatenate([xp.zeros(n + 1 - num.shape[-1], num.dtype), num])
    num, den = num / den[0], den / den[0]
    d = num[0]
    b = num[1:] - d * den[1:]
    shift = xp.eye(n, k=-1, dtype=den.dtype)
    first = (xp.arange(n) == 0).astype(den.dtype)
    a = shift - first[:, None] * den[1:][None, :]
    return a, first, b, d


def pade(delay: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``[order/order]`` Pade approximant of ``exp(-delay s)`` as ``(num, den)``
    (descending, ``den`` monic); ``delay = 0`` or ``order = 0`` gives ``(1, 1)``."""
    if delay <= 0 or order <= 0:
        return np.ones(1), np.ones(1)
    n = order
    c = np.array(
        [
            factorial(2 * n - k)
            * factorial(n)
            / (factorial(2 * n) * factorial(k) * factorial(n - k))
            for k in range(n + 1)
        ]
    )
    powers = delay ** np.arange(n + 1)
    den = (c * powers)[::-1]
    num = (c * powers * (-1.0) ** np.arange(n + 1))[::-1]
    return num / den[0], den / den[0]


def pade_order(delay: float, w_max: float) -> int:
    """Pade order for a dead time: enough that the approximant's phase holds to a few
    degrees up to ``w_max`` (``order >= w_max delay / 2 + 2``), 2 to 10."""
    if delay <= 0:
        return 0
    return int(np.clip(np.ceil(0.5 * w_max * delay) + 2, 2, 10))


def series(first, second, xp=np):
    """``second(first(.))`` of two state-space SISO systems ``(A, B, C, D)``."""
    a1, b1, c1, d1 = first
    a2, b2, c2, d2 = second
    n1, n2 = a1.shape[0], a2.shape[0]
    a = xp.block([[a1, xp.zeros((n1, n2))], [b2[:, None] * c1[None, :], a2]])
    b = xp.concatenate([b1, b2 * d1])
    c = xp.concatenate([d2 * c1, c2])
    return a, b, c, d2 * d1


@dataclass(frozen=True)
class PlantModel:
    """A SISO plant ``G(s) exp(-delay s)`` for continuous analysis (float64 numpy).

    ``ss`` realises ``G`` in series after the Pade section of the dead time (the time
    domain); :meth:`response` is exact (the delay as ``exp(-j w delay)``).
    """

    num: np.ndarray
    den: np.ndarray
    delay: float = 0.0
    pade_order: int = 0

    @classmethod
    def of(cls, plant, w_max: float | None = None) -> "PlantModel":
        """From a :class:`~gencontrol_jax.plants.TransferFunctionPlant` (gain folded in)."""
        g = float(np.ravel(np.asarray(plant.gain))[0])
        num, den = np.asarray(plant.num, float) * g, np.asarray(plant.den, float)
        delay = float(plant.delay)
        w_max = w_max if w_max is not None else 10.0 * plant.fastest_frequency()
        return cls(num=num, den=den, delay=delay, pade_order=pade_order(delay, w_max))

    @property
    def ss(self):
        """``(A, B, C, D)``, balanced (a diagonal similarity: companion forms of a
        high-order Pade section span many decades)."""
        from scipy.linalg import matrix_balance

        g = realise(self.num, self.den, xp=np)
        if self.pade_order:
            g = series(realise(*pade(self.delay, self.pade_order), xp=np), g)
        a, b, c, d = g
        n = a.shape[0]
        if n == 0:
            return g
        # balance the system matrix [[A, B], [C, 0]] (as MATLAB's ssbal): a state scaling
        # that evens A, B and C out together (balancing A alone left C at 1e9 beside B
        # at 1e-5, and the closed loop built from them overflowed expm)
        m = np.block([[a, b[:, None]], [c[None, :], np.zeros((1, 1))]])
        _, (scale, _) = matrix_balance(m, permute=False, separate=True)
        sc = scale[:n] / scale[n]
        return a * sc[None, :] / sc[:, None], b / sc, c * sc, d

    def response(self, w) -> np.ndarray:
        s = 1j * np.asarray(w, float)
        return np.polyval(self.num, s) / np.polyval(self.den, s) * np.exp(-self.delay * s)

    def dc_gain(self) -> float:
        return np.inf if self.den[-1] == 0 else float(self.num[-1] / self.den[-1])

    def poles(self) -> np.ndarray:
        return np.roots(self.den)


def balance(a, b, c_rows, iterations: int = 8):
    """A diagonal similarity ``D^-1 a D`` that evens out row and column norms
    (Osborne's iteration, vectorised; jittable), with ``D^-1 b`` and ``c_rows D``: the
    closed loop's exponential and outputs are unchanged, ``expm`` sees a tame matrix."""
    n = a.shape[0]
    off = 1.0 - jnp.eye(n, dtype=a.dtype)
    d = jnp.ones(n, a.dtype)
    for _ in range(iterations):
        m = jnp.abs(a * d[None, :] / d[:, None]) * off
        r, c = jnp.sum(m, axis=1), jnp.sum(m, axis=0)
        ok = (r > 0) & (c > 0)
        f = jnp.where(ok, jnp.sqrt(jnp.where(ok, c, 1.0) / jnp.where(ok, r, 1.0)), 1.0)
        d = d / f
    return a * d[None, :] / d[:, None], b / d, c_rows * d[None, :]


def closed_loop(plant_ss, c_ss, f_ss, xp=jnp):
    """The loop ``u = C (F r - y)``, ``y = G u`` as ``(A, B, cy, dy, cu, du)``.

    States are ``[plant (with delay section), C, F]``; ``y = cy x + dy r`` and
    ``u = cu x + du r``. A direct feedthrough in both ``C`` and ``G`` is solved
    algebraically (``1 + Dc Dg`` must be nonzero).
    """
    ap, bp, cp, dp = (xp.asarray(v) for v in plant_ss)
    ac, bc, cc, dc = c_ss
    af, bf, cf, df = f_ss
    n_p, n_c, n_f = ap.shape[0], ac.shape[0], af.shape[0]
    dt = jnp.result_type(ac, af)
    ap, bp, cp, dp = (v.astype(dt) for v in (ap, bp, cp, dp))
    g = 1.0 / (1.0 + dc * dp)
    # u = g (cc xc + dc (cf xf + df r) - dc cp xp)
    cu = g * xp.concatenate([-dc * cp, cc, dc * cf])
    du = g * dc * df
    cy = xp.concatenate([cp, xp.zeros(n_c + n_f, dt)]) + dp * cu
    dy = dp * du
    # e = F r - y = cf xf + df r - y
    ce = xp.concatenate([xp.zeros(n_p + n_c, dt), cf]) - cy
    de = df - dy
    rows_p = xp.concatenate([ap, xp.zeros((n_p, n_c + n_f), dt)], axis=1) + bp[:, None] * cu
    rows_c = (
        xp.concatenate([xp.zeros((n_c, n_p), dt), ac, xp.zeros((n_c, n_f), dt)], axis=1)
        + bc[:, None] * ce
    )
    rows_f = xp.concatenate([xp.zeros((n_f, n_p + n_c), dt), af], axis=1)
    a = xp.concatenate([rows_p, rows_c, rows_f], axis=0)
    b = xp.concatenate([bp * du, bc * de, bf])
    return a, b, cy, dy, cu, du
