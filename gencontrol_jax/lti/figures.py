"""Exact continuous-time figures of a linear loop, vmappable over a swarm.

For a plant :class:`~gencontrol_jax.lti.systems.PlantModel` and a controller
``u = C(s) (F(s) r - y)`` given by coefficient arrays, :func:`loop_figures` computes in
one traceable function:

- **frequency domain, exact** (dead time as ``exp(-j w tau)``) on a dense log grid:
  phase margin (python-control's convention: at the gain crossover with the smallest
  ``|PM|``), gain margin (the ``-180`` crossing closest to 0 dB), the crossover
  frequency, the sensitivity peak ``Ms = max |1 / (1 + L)|`` and the closed-loop
  bandwidth (first ``-3 dB`` of ``|T / T(0)|``);
- **time domain, exact for the unit step**: the closed loop (dead time as a Pade
  section of :func:`~gencontrol_jax.lti.systems.pade_order`) is discretised exactly at
  the output grid (``expm`` of the augmented matrix; a constant reference makes the
  hold exact), so ``y(t_k)`` and ``u(t_k)`` carry no integration error. Overshoot and
  the settling time follow ``control.step_info`` (relative to the final value
  ``T(0)``; the band exit is interpolated between grid points); the steady-state
  error is ``|1 - T(0)|``;
- **stability** from the spectral abscissa ``max Re(lambda)`` of the closed-loop
  matrix, read from the spectral radius of its exponential (no eigensolver: any
  backend).

The plant enters as arrays padded to a fixed state size (decoupled states with poles far
in the left half-plane), so plants of different orders share one compiled program.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..analysis.linearise import spectral_radius
from .systems import PlantModel, balance, closed_loop, realise

PLANT_STATES = 16  # plant order + Pade order, padded
N_FREQUENCIES = 1200
N_TIMES = 1200


class LoopData(eqx.Module):
    """The plant side of the loop and the grids (arrays only: one compile for all plants)."""

    a: jax.Array
    b: jax.Array
    c: jax.Array
    d: jax.Array
    w: jax.Array  # rad/s
    p_re: jax.Array  # exact plant response on w (delay included)
    p_im: jax.Array
    h: jax.Array  # time step of the output grid, s
    num0: jax.Array  # G(0) = num0 / den0 (constant terms, sign included)
    den0: jax.Array

    @classmethod
    def build(
        cls,
        plant: PlantModel,
        *,
        t_end: float,
        w_min: float,
        w_max: float,
        n_states: int = PLANT_STATES,
        n_frequencies: int = N_FREQUENCIES,
        sign: float = 1.0,
    ) -> "LoopData":
        """``sign`` multiplies the plant (the feedback sign folded into the plant)."""
        a, b, c, d = plant.ss
        n = a.shape[0]
        if n > n_states:
            raise ValueError(
                f"LoopData: plant order plus Pade order {n} exceeds the padded size {n_states}"
            )
        h = t_end / (N_TIMES - 1)  # the scan of time_figures has N_TIMES samples
        pad = n_states - n
        a_full = np.zeros((n_states, n_states))
        a_full[:n, :n] = a
        a_full[n:, n:] = -(30.0 / h) * np.eye(pad)  # decoupled, stable, gone in one step
        w = np.logspace(np.log10(w_min), np.log10(w_max), n_frequencies)
        p = sign * plant.response(w)
        f = jnp.result_type(float)
        return cls(
            a=jnp.asarray(a_full, f),
            b=jnp.asarray(np.concatenate([b, np.zeros(pad)]), f),
            c=jnp.asarray(sign * np.concatenate([c, np.zeros(pad)]), f),
            d=jnp.asarray(sign * d, f),
            w=jnp.asarray(w, f),
            p_re=jnp.asarray(p.real, f),
            p_im=jnp.asarray(p.imag, f),
            h=jnp.asarray(h, f),
            num0=jnp.asarray(sign * plant.num[-1], f),
            den0=jnp.asarray(plant.den[-1], f),
        )

    def times(self) -> np.ndarray:
        return np.arange(N_TIMES) * float(self.h)


class Figures(eqx.Module):
    """Continuous figures of one loop (scalars; ``y``, ``u`` on the output grid)."""

    phase_margin: jax.Array  # deg (inf: no crossover)
    crossover: jax.Array  # rad/s (nan: none)
    gain_margin: jax.Array  # absolute (inf: no -180 crossing)
    ms: jax.Array
    bandwidth: jax.Array  # rad/s (inf: beyond the grid)
    abscissa: jax.Array  # max Re(closed-loop pole), 1/s
    stable: jax.Array
    final: jax.Array  # T(0)
    steady_state_error: jax.Array
    overshoot: jax.Array  # fraction of the final value
    settling_time: jax.Array  # s (inf: not settled within the grid)
    settle_proxy: jax.Array  # settling_time, or beyond the grid how far from settled
    rise_time: jax.Array  # 10-90 %, s
    peak_input: jax.Array  # max |u(t)| over the step response
    y: jax.Array
    u: jax.Array

    def summary(self) -> dict[str, float]:
        names = (
            "phase_margin",
            "crossover",
            "gain_margin",
            "ms",
            "bandwidth",
            "abscissa",
            "final",
            "steady_state_error",
            "overshoot",
            "settling_time",
            "rise_time",
            "peak_input",
        )
        out = {n: float(getattr(self, n)) for n in names}
        out["stable"] = bool(self.stable)
        return out


def _polyval(coeffs, s):
    out = jnp.zeros_like(s)
    for i in range(coeffs.shape[-1]):
        out = out * s + coeffs[i]
    return out


def margins(w, lj, fj):
    """``(PM deg, crossover, GM, Ms, bandwidth)`` of a loop gain ``lj = L(j w)`` on the
    grid ``w`` (``fj``: the setpoint filter, for the bandwidth of ``F L / (1 + L)``)."""
    mag = jnp.abs(lj)
    lm = jnp.log(jnp.maximum(mag, 1e-30))
    lw = jnp.log(w)
    # gain crossovers: sign changes of log|L|
    cross = (lm[:-1] > 0) != (lm[1:] > 0)
    t = jnp.clip(lm[:-1] / jnp.where(cross, lm[:-1] - lm[1:], 1.0), 0.0, 1.0)
    ang0 = jnp.angle(lj[:-1])
    dang = jnp.angle(lj[1:] / lj[:-1])
    pm_all = jnp.mod(jnp.degrees(ang0 + t * dang), 360.0) - 180.0
    pick = jnp.where(cross, jnp.abs(pm_all), jnp.inf)
    k = jnp.argmin(pick)
    has_cross = jnp.any(cross)
    pm = jnp.where(has_cross, pm_all[k], jnp.inf)
    wc = jnp.where(has_cross, jnp.exp(lw[k] + t[k] * (lw[k + 1] - lw[k])), jnp.nan)
    # phase crossings of -180 deg: Im L changes sign with Re L < 0
    im, re = lj.imag, lj.real
    pc = ((im[:-1] > 0) != (im[1:] > 0)) & (re[:-1] < 0) & (re[1:] < 0)
    tp = jnp.clip(im[:-1] / jnp.where(pc, im[:-1] - im[1:], 1.0), 0.0, 1.0)
    lm_cross = lm[:-1] + tp * (lm[1:] - lm[:-1])
    pick_g = jnp.where(pc, jnp.abs(lm_cross), jnp.inf)
    kg = jnp.argmin(pick_g)
    gm = jnp.where(jnp.any(pc), jnp.exp(-lm_cross[kg]), jnp.inf)
    ms = jnp.max(1.0 / jnp.abs(1.0 + lj))
    tj = jnp.abs(fj * lj / (1.0 + lj))
    below = tj < tj[0] / jnp.sqrt(2.0)
    bw = jnp.where(jnp.any(below), w[jnp.argmax(below)], jnp.inf)
    return pm, wc, gm, ms, bw


def frequency_figures(data: LoopData, c, f):
    """Margins, crossover, Ms and bandwidth on the grid (exact plant response)."""
    s = 1j * data.w
    cj = _polyval(c[0], s) / _polyval(c[1], s)
    fj = _polyval(f[0], s) / _polyval(f[1], s)
    return margins(data.w, cj * (data.p_re + 1j * data.p_im), fj)


BLOCK = 24  # output samples per outer step of the step response


def _step_response(phi, gam, cy, dy, cu, du):
    """``y_k, u_k`` of ``x_{k+1} = phi x_k + gam`` from rest, ``k < N_TIMES``, in
    blocks of ``B``: ``y_{kB + j} = (cy phi^j) x_{kB} + cy g_j + dy`` with
    ``g_j = sum_{i<j} phi^i gam`` (two short scans instead of one of ``N_TIMES`` steps:
    the CPU loop overhead is per iteration; per block one ``(B, n) x (n,)`` product).
    Returns ``(y, u, phi^B)``."""
    n = phi.shape[0]
    rows = jnp.stack([cy, cu])

    def power(carry, _):
        r, p, g = carry  # rows phi^j, phi^j, g_j
        return (r @ phi, phi @ p, phi @ g + gam), (r, rows @ g)

    (_, p_block, g_block), (r_pow, r_off) = jax.lax.scan(
        power, (rows, jnp.eye(n, dtype=phi.dtype), jnp.zeros(n, phi.dtype)), None, length=BLOCK
    )
    d = jnp.stack([dy, du])

    def outer(x, _):
        out = r_pow @ x + r_off + d  # (BLOCK, 2)
        return p_block @ x + g_block, out

    blocks = -(-N_TIMES // BLOCK)
    _, out = jax.lax.scan(outer, jnp.zeros(n, phi.dtype), None, length=blocks)
    out = out.reshape(-1, 2)[:N_TIMES]
    return out[:, 0], out[:, 1], p_block


def _dc_gain(plant_num, plant_den, c, f):
    """``T(0) = F(0) C(0) G(0) / (1 + C(0) G(0))`` from the polynomials' constant terms
    (no solve; ``inf`` or ``nan`` when the closed loop has a pole at the origin)."""
    cn, cd = c[0][-1], c[1][-1]
    fn, fd = f[0][-1], f[1][-1]
    num = fn * cn * plant_num
    den = fd * (cd * plant_den + cn * plant_num)
    return num / den


def time_figures(data: LoopData, c, f, band: float = 0.02):
    """Exact unit-step response of the closed loop and its figures."""
    c_ss, f_ss = realise(*c), realise(*f)
    a, b, cy, dy, cu, du = closed_loop((data.a, data.b, data.c, data.d), c_ss, f_ss)
    a, b, rows = balance(a, b, jnp.stack([cy, cu]))
    cy, cu = rows[0], rows[1]
    n = a.shape[0]
    h = data.h
    aug = jnp.zeros((n + 1, n + 1), a.dtype).at[:n, :n].set(a * h).at[:n, n].set(b * h)
    e = jax.scipy.linalg.expm(aug)
    phi, gam = e[:n, :n], e[:n, n]

    y, u, p_block = _step_response(phi, gam, cy, dy, cu, du)
    rho = spectral_radius(p_block, squarings=24)
    abscissa = jnp.log(jnp.maximum(rho, 1e-300)) / (h * BLOCK)
    stable = abscissa < 0.0
    final = _dc_gain(data.num0, data.den0, c, f)
    t = jnp.arange(N_TIMES) * h
    ok = stable & jnp.isfinite(final) & (jnp.abs(final) > 1e-9)
    fin = jnp.where(ok, final, 1.0)
    dev = jnp.abs(y / fin - 1.0) - band
    outside = dev >= 0
    last = N_TIMES - 1 - jnp.argmax(outside[::-1])  # last sample outside the band
    never = ~jnp.any(outside)
    nxt = jnp.minimum(last + 1, N_TIMES - 1)
    frac = jnp.clip(dev[last] / jnp.where(dev[last] > dev[nxt], dev[last] - dev[nxt], 1.0), 0, 1)
    ts = jnp.where(never, 0.0, t[last] + frac * h)
    # a loop still outside the band at the end of the grid: settling_time is inf, and
    # the search reads how far it still is (t_end (1 + deviation / band), continuous
    # with a loop that just settles at the end) instead of a flat inf
    t_end = t[-1]
    unsettled = t_end * (1.0 + jnp.maximum(dev[-1], 0.0) / band)
    settle_proxy = jnp.where(outside[-1], unsettled, ts)
    settle_proxy = jnp.where(ok, settle_proxy, jnp.inf)
    ts = jnp.where(outside[-1] | ~ok, jnp.inf, ts)
    overshoot = jnp.maximum(jnp.max(jnp.abs(y)) - jnp.abs(fin), 0.0) / jnp.abs(fin)
    overshoot = jnp.where(ok, overshoot, jnp.inf)
    sgn = jnp.sign(fin)
    t10 = t[jnp.argmax(sgn * (y - 0.1 * fin) >= 0)]
    t90 = t[jnp.argmax(sgn * (y - 0.9 * fin) >= 0)]
    rise = jnp.where(ok & jnp.any(sgn * (y - 0.9 * fin) >= 0), t90 - t10, jnp.inf)
    sse = jnp.where(ok, jnp.abs(1.0 - final), jnp.inf)
    return dict(
        abscissa=abscissa,
        stable=stable,
        final=final,
        steady_state_error=sse,
        overshoot=overshoot,
        settling_time=ts,
        settle_proxy=settle_proxy,
        rise_time=rise,
        peak_input=jnp.max(jnp.abs(u)),
        y=y,
        u=u,
    )


def loop_figures(data: LoopData, c, f, band: float = 0.02) -> Figures:
    """All figures of the loop ``u = C (F r - y)``; ``c``, ``f`` are ``(num, den)``
    (computed in the dtype of ``data``)."""
    c, f = jax.tree.map(lambda v: jnp.asarray(v, data.a.dtype), (tuple(c), tuple(f)))
    pm, wc, gm, ms, bw = frequency_figures(data, c, f)
    return Figures(
        phase_margin=pm,
        crossover=wc,
        gain_margin=gm,
        ms=ms,
        bandwidth=bw,
        **time_figures(data, c, f, band),
    )


def controller_figures(data: LoopData, controller, band: float = 0.02) -> Figures:
    """:func:`loop_figures` of an :class:`~gencontrol_jax.controllers.base.AbstractContinuous`."""
    return loop_figures(data, controller.feedback(), controller.prefilter(), band)
