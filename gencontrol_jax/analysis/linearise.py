"""Linear analysis of a closed loop around its operating point.

The loop is linearised *as it is simulated*: the plant's one-period map
``x[k+1] = advance(x[k], u)`` (its segments, integrator and latch; so a switched
converter's period map is linearised too) and the controller's update
``(u, s[k+1]) = controller(meas, r, s[k])`` are differentiated with
``jax.jacfwd`` at the operating point (by default the state reached at the end of
the scenario). The input delay (dead time plus optional computation delay) enters
exactly as ``z^-m`` with a fractional split inside the period.

The loop is broken at the plant input. With ``P(z)`` the map from the applied input
to the controller's measurements and ``K(z)`` the controller's map from the
measurements to its command, the **loop gain** is ``L(z) = -K(z) P(z)`` (negative
feedback convention: a proportional law ``u = kp (r - y)`` gives ``L = kp P``).
Margins follow python-control's ``stability_margins`` conventions:

- phase margin ``PM = (angle L(w_c) mod 360) - 180`` deg at a gain crossover ``|L| = 1``,
  the one with the smallest ``|PM|``; ``inf`` without a crossover;
- gain margin ``GM = 1 / |L(w_180)|`` (reported in dB) at a crossing of the negative
  real axis, the one closest to 0 dB; ``inf`` without one;
- sensitivity peak ``Ms = max |1 / (1 + L)|`` (input sensitivity);
- bandwidth: the lowest frequency at which the closed-loop reference-to-output gain
  falls 3 dB below its low-frequency value;
- closed-loop poles: eigenvalues ``z`` of the closed-loop matrix and their
  continuous-time equivalents ``s = ln(z) / dt``.

Frequencies are in rad/s, up to the Nyquist frequency ``pi / dt``.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._linalg import solve_small
from ..controllers import AbstractController
from ..integrators import RK4, AbstractIntegrator
from ..plants import AbstractPlant
from ..scenario import Scenario
from ..simulation import advance, delay_split, rollout


class OperatingPoint(eqx.Module):
    """Where the loop is linearised: plant state, controller state, input, signals."""

    x: jax.Array
    controller_state: object
    u: jax.Array
    reference: jax.Array
    exogenous: dict


class LinearLoop(eqx.Module):
    """The linearised loop (discrete time, control period ``dt``).

    Plant: ``x+ = phi x + g_now u[k-m] + g_prev u[k-m-1]``, measurements
    ``meas = cm x``, output ``y = cy x``. Controller: ``s+ = a_s s + b_s meas + e_s r``,
    ``u = c_s s + d_s meas + f_s r``.
    """

    phi: jax.Array
    g_now: jax.Array
    g_prev: jax.Array
    cm: jax.Array
    cy: jax.Array
    a_s: jax.Array
    b_s: jax.Array
    c_s: jax.Array
    d_s: jax.Array
    e_s: jax.Array
    f_s: jax.Array
    dt: float = eqx.field(static=True)
    m: int = eqx.field(static=True)
    fractional: bool = eqx.field(static=True)
    measurement_names: tuple[str, ...] = eqx.field(static=True)

    def closed_loop_matrix(self, xp=jnp):
        """Closed-loop state matrix over ``[x, u[k-1..k-p], s]`` (``p`` buffered inputs)."""
        a = _raw_matrix(self, xp)
        # A state whose row or column is a unit vector has an eigenvalue 1 of its own
        # (the matrix is block-triangular in it), which would read as a marginal pole:
        # - row = e_j (s+ = s): it only holds a constant (an initial value, a flag);
        # - column = e_j: an integral or adaptation state that is driven but that the
        #   loop does not feed back at this operating point (an adaptive switching
        #   gain multiplying sat(s / phi) at s = 0).
        # Neither is part of the loop's dynamics, so they are moved to z = 0 and the
        # stability of the rest is what the figures report (:meth:`decoupled_states`).
        eye = xp.eye(a.shape[0])
        decoupled = self._decoupled(a, xp)
        return xp.where(decoupled[:, None] & (eye > 0), 0.0, a)

    def _decoupled(self, a, xp):
        eye = xp.eye(a.shape[0])
        off = xp.abs(a - eye)
        tol = 1e-7 * (1.0 + xp.max(xp.abs(a)))
        return xp.all(off < 1e-7, axis=1) | xp.all(off < tol, axis=0)

    def decoupled_states(self) -> list[int]:
        """Indices (in ``[x, u-buffer, controller state]``) of the states with a pole at
        z = 1 of their own that :meth:`closed_loop_matrix` sets aside (host, numpy)."""
        n, ns = self.phi.shape[0], self.a_s.shape[0]
        p = self.m + (1 if self.fractional else 0)
        if not (n + p + ns):
            return []
        raw = jax.tree.map(lambda v: np.asarray(v, np.float64), self)
        a = _raw_matrix(raw)
        return [int(i) for i in np.flatnonzero(self._decoupled(a, np))]

    def response(self, w, xp=jnp):
        """``(L, T_ry)`` at frequencies ``w`` (rad/s): loop gain and reference-to-output."""
        z = xp.exp(1j * xp.asarray(w) * self.dt)
        n, ns = self.phi.shape[0], self.a_s.shape[0]
        eye = xp.eye(n)
        zi = (z[:, None, None] * eye[None] - self.phi[None]).astype(z.dtype)
        g = self.g_now[None, :] + self.g_prev[None, :] / z[:, None]
        xu = _solve(xp, zi, g[..., None].astype(z.dtype))[..., 0]  # (F, n)
        xu = xu * (z ** (-self.m))[:, None]
        p_meas = xu @ self.cm.T  # (F, p)
        p_y = xu @ self.cy  # (F,)
        if ns:
            zs = (z[:, None, None] * xp.eye(ns)[None] - self.a_s[None]).astype(z.dtype)
            rhs = xp.concatenate([self.b_s, self.e_s[:, None]], axis=1).astype(z.dtype)
            sol = _solve(xp, zs, xp.broadcast_to(rhs, (z.shape[0], *rhs.shape)))
            k_meas = self.c_s @ sol[..., :-1] + self.d_s
            k_ref = sol[..., -1] @ self.c_s + self.f_s
        else:
            k_meas = xp.broadcast_to(self.d_s, p_meas.shape).astype(z.dtype)
            k_ref = xp.broadcast_to(self.f_s, z.shape).astype(z.dtype)
        loop = -xp.sum(k_meas * p_meas, axis=-1)
        t_ry = p_y * k_ref / (1.0 + loop)
        return loop, t_ry


def _raw_matrix(self, xp=np):
    """The closed-loop matrix of a :class:`LinearLoop` as linearised (no state set aside)."""
    n, ns = self.phi.shape[0], self.a_s.shape[0]
    p = self.m + (1 if self.fractional else 0)
    size = n + p + ns
    # the fresh command u[k] = c_s s + d_s cm x
    u_row = xp.concatenate([self.d_s @ self.cm, xp.zeros(p), self.c_s])
    rows = []
    # plant rows: the applied pieces are u[k-m] (and u[k-m-1]) from (u[k], buffer)
    plant = xp.concatenate([self.phi, xp.zeros((n, p + ns))], axis=1)

    def piece(j, g):  # contribution of u[k-j] with input vector g
        if j == 0:
            return g[:, None] * u_row[None, :]
        col = xp.zeros((n, size))
        sel = xp.zeros(size)
        sel = _set(xp, sel, n + j - 1, 1.0)
        return col + g[:, None] * sel[None, :]

    plant = plant + piece(self.m, self.g_now)
    if self.fractional:
        plant = plant + piece(self.m + 1, self.g_prev)
    rows.append(plant)
    if p:
        shift = [u_row[None, :]]
        for j in range(1, p):
            e = _set(xp, xp.zeros(size), n + j - 1, 1.0)
            shift.append(e[None, :])
        rows.append(xp.concatenate(shift, axis=0))
    if ns:
        ctrl = xp.concatenate([self.b_s @ self.cm, xp.zeros((ns, p)), self.a_s], axis=1)
        rows.append(ctrl)
    return xp.concatenate(rows, axis=0)


def _solve(xp, a, b):
    return solve_small(a, b) if xp is jnp else np.linalg.solve(a, b)


def _set(xp, v, i, value):
    if xp is jnp:
        return v.at[i].set(value)
    v = v.copy()
    v[i] = value
    return v


# --- linearisation ----------------------------------------------------------------------


def operating_point(
    plant: AbstractPlant,
    controller: AbstractController,
    scenario: Scenario,
    *,
    integrator: AbstractIntegrator = RK4(),
    delay: bool = False,
) -> OperatingPoint:
    """The state the closed loop reaches at the end of ``scenario`` (jittable)."""
    res = rollout(plant, controller, scenario, integrator=integrator, delay=delay)
    r, w = scenario.signals(scenario.n_periods - 1)
    return op_from_result(res, r, w)


def op_from_result(res, reference, exogenous) -> OperatingPoint:
    return OperatingPoint(
        x=res.final_state,
        controller_state=res.final_controller_state,
        u=res.final_input,
        reference=reference,
        exogenous=exogenous,
    )


def linearise(
    plant: AbstractPlant,
    controller: AbstractController,
    op: OperatingPoint,
    dt: float,
    *,
    integrator: AbstractIntegrator = RK4(),
    delay: bool = False,
) -> LinearLoop:
    """Jacobians of the plant's period map and of the controller at ``op`` (jittable)."""
    f = jnp.result_type(float)
    m, frac = delay_split(plant, dt, delay)
    w = op.exogenous
    x0 = jnp.asarray(op.x, f)
    u0 = jnp.asarray(op.u, f)

    if frac:

        def period(x, u_prev, u_now):
            x_mid = advance(plant, integrator, x, u_prev, w, frac * dt)
            return advance(plant, integrator, x_mid, u_now, w, (1.0 - frac) * dt)

        phi, g_prev, g_now = jax.jacfwd(period, argnums=(0, 1, 2))(x0, u0, u0)
    else:
        phi, g_now = jax.jacfwd(lambda x, u: advance(plant, integrator, x, u, w, dt), (0, 1))(
            x0, u0
        )
        g_prev = jnp.zeros_like(g_now)

    meas0 = plant.measure(x0, w)
    names = tuple(sorted(meas0))

    def meas_vec(x):
        mm = plant.measure(x, w)
        return jnp.stack([jnp.asarray(mm[k], f) for k in names])

    cm = jax.jacfwd(meas_vec)(x0)
    cy = jax.jacfwd(lambda x: jnp.asarray(plant.measure(x, w)["y"], f))(x0)

    dyn, static = eqx.partition(op.controller_state, eqx.is_inexact_array)
    s0, unravel = jax.flatten_util.ravel_pytree(dyn)
    mv0 = meas_vec(x0)
    lo, hi = plant.input_bounds()

    def ctrl(s, mv, r):
        state = eqx.combine(unravel(s), static)
        meas = {k: mv[i] for i, k in enumerate(names)}
        u, new = controller(meas, r, state, dt)
        u = jnp.clip(jnp.reshape(jnp.asarray(u, f), ()), lo, hi)
        new_dyn, _ = eqx.partition(new, eqx.is_inexact_array)
        return u, jax.flatten_util.ravel_pytree(new_dyn)[0]

    r0 = jnp.asarray(op.reference, f)
    (c_s, d_s, f_s), (a_s, b_s, e_s) = jax.jacfwd(ctrl, argnums=(0, 1, 2))(s0, mv0, r0)
    return LinearLoop(
        phi=phi,
        g_now=g_now,
        g_prev=g_prev,
        cm=cm,
        cy=cy,
        a_s=jnp.reshape(a_s, (s0.size, s0.size)),
        b_s=jnp.reshape(b_s, (s0.size, len(names))),
        c_s=jnp.reshape(c_s, (s0.size,)),
        d_s=jnp.reshape(d_s, (len(names),)),
        e_s=jnp.reshape(e_s, (s0.size,)),
        f_s=jnp.reshape(f_s, ()),
        dt=float(dt),
        m=m,
        fractional=bool(frac),
        measurement_names=names,
    )


# --- figures in JAX (the objective's hot path) -------------------------------------------


class LoopFigures(eqx.Module):
    """Frequency-domain figures of one loop (JAX scalars; ``inf`` where undefined)."""

    phase_margin: jax.Array  # deg
    gain_margin: jax.Array  # dB
    gain_crossover: jax.Array  # rad/s
    phase_crossover: jax.Array  # rad/s
    sensitivity_peak: jax.Array
    bandwidth: jax.Array  # rad/s
    spectral_radius: jax.Array  # of the closed-loop matrix (|z| of the slowest pole)
    max_pole_real: jax.Array  # 1/s, continuous equivalent ln(rho) / dt

    def summary(self) -> dict[str, float]:
        return {k: float(np.max(np.asarray(getattr(self, k)))) for k in self.__dataclass_fields__}


def frequency_grid(dt: float, n: int = 400, decades: float = 5.0) -> np.ndarray:
    """Log-spaced frequencies from ``10^-decades`` of Nyquist up to just below it."""
    nyq = np.pi / dt
    return nyq * np.logspace(-decades, np.log10(0.999), n)


def spectral_radius(a: jax.Array, squarings: int = 40) -> jax.Array:
    """``max |eig(a)|`` without an eigensolver (runs on any backend, jittable).

    Gelfand's formula ``rho = lim ||a^k||^(1/k)`` with ``k = 2^squarings`` by repeated
    squaring, renormalising each square and accumulating the logarithms.
    """
    tiny = jnp.finfo(a.dtype).tiny

    def step(carry, j):
        mat, log_rho = carry
        sq = mat @ mat
        nrm = jnp.maximum(jnp.linalg.norm(sq), tiny)
        return (sq / nrm, log_rho + jnp.log(nrm) * 0.5 ** (j + 1)), None

    nrm0 = jnp.maximum(jnp.linalg.norm(a), tiny)
    (_, log_rho), _ = jax.lax.scan(
        step, (a / nrm0, jnp.log(nrm0)), jnp.arange(squarings, dtype=a.dtype)
    )
    return jnp.exp(log_rho)


def loop_figures(lin: LinearLoop, w=None) -> LoopFigures:
    """Margins, crossovers, sensitivity peak, bandwidth and stability on a grid (jittable).

    Crossings are located between grid points by linear interpolation in
    ``log w`` (gain) and of ``Im L`` (phase); :func:`analyse` refines them exactly.
    """
    w = jnp.asarray(frequency_grid(lin.dt) if w is None else w, jnp.result_type(float))
    loop, t_ry = lin.response(w)
    inf = jnp.asarray(jnp.inf, w.dtype)
    logw = jnp.log(w)
    lmag = jnp.log(jnp.maximum(jnp.abs(loop), 1e-30))
    a, b = lmag[:-1], lmag[1:]
    gain_cross = (a >= 0) != (b >= 0)
    t = jnp.where(gain_cross, a / jnp.where(a == b, 1.0, a - b), 0.0)
    # phase at the crossing: interpolate the angle increment (no unwrapping needed)
    dphase = jnp.angle(loop[1:] / loop[:-1])
    phase = jnp.angle(loop[:-1]) + t * dphase
    pm = jnp.remainder(jnp.degrees(phase), 360.0) - 180.0
    pm_all = jnp.where(gain_cross, pm, inf)
    i_pm = jnp.argmin(jnp.abs(pm_all))
    w_c = jnp.exp(logw[:-1] + t * (logw[1:] - logw[:-1]))
    phase_margin = pm_all[i_pm]
    gain_crossover = jnp.where(jnp.isfinite(phase_margin), w_c[i_pm], jnp.nan)

    im_a, im_b = loop[:-1].imag, loop[1:].imag
    phase_cross = ((im_a >= 0) != (im_b >= 0)) & (im_a != im_b)
    s = jnp.where(phase_cross, im_a / jnp.where(im_a == im_b, 1.0, im_a - im_b), 0.0)
    re = loop[:-1].real + s * (loop[1:].real - loop[:-1].real)
    neg = phase_cross & (re < 0)
    gm_db = jnp.where(neg, -20.0 * jnp.log10(jnp.maximum(-re, 1e-30)), inf)
    # the Nyquist frequency itself (L is real there)
    nyq = loop[-1]
    gm_nyq = jnp.where(nyq.real < 0, -20.0 * jnp.log10(jnp.maximum(-nyq.real, 1e-30)), inf)
    gm_all = jnp.concatenate([gm_db, gm_nyq[None]])
    i_gm = jnp.argmin(jnp.abs(gm_all))
    w_p = jnp.concatenate([w[:-1] + s * (w[1:] - w[:-1]), w[-1:]])
    gain_margin = gm_all[i_gm]
    phase_crossover = jnp.where(jnp.isfinite(gain_margin), w_p[i_gm], jnp.nan)

    ms = jnp.max(jnp.abs(1.0 / (1.0 + loop)))
    tmag = jnp.abs(t_ry)
    below = tmag < tmag[0] / jnp.sqrt(2.0)
    bandwidth = jnp.where(jnp.any(below), w[jnp.argmax(below)], inf)
    rho = spectral_radius(lin.closed_loop_matrix())
    return LoopFigures(
        phase_margin=phase_margin,
        gain_margin=gain_margin,
        gain_crossover=gain_crossover,
        phase_crossover=phase_crossover,
        sensitivity_peak=ms,
        bandwidth=bandwidth,
        spectral_radius=rho,
        max_pole_real=jnp.log(jnp.maximum(rho, 1e-30)) / lin.dt,
    )
