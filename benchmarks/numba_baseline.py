"""A numba ``prange`` baseline of the closed loop the tuner evaluates: what a user would
write instead of JAX.

The paper case's averaged boost (``BoostAveraged``: CCM/DCM, parasitics, the diode
blocking reverse current) under the boundary-layer SMC template, RK4 with one step per
control period (``RK4()``), the duty sanitised and clipped as ``rollout`` does, and the
same arithmetic as ``gencontrol_jax/plants/boost.py`` (reciprocals included). Every lane
(a particle, or a particle x batch member) has its own plant parameters, input voltage
and gains; lanes run in parallel (``prange``), each one a scalar loop over control
periods. Per lane it accumulates a cost proxy online, as the JAX scan does: ITAE (time
since the segment start x |e| / |ref| x dt), the duty's total variation, the peak
|e| / |ref|, and the divergence flag that freezes the state. The JAX scan accumulates
more per period (per-segment overshoot, settling bands, steady-state windows), so this
baseline does less work than the JAX rows it is compared with.

``tests/test_numba_baseline.py`` checks it against the JAX simulator.

    from numba_baseline import closed_loop, lane_inputs
    out = closed_loop(*lane_inputs(plants, scenarios, gains), dtype=np.float64)
"""

import numpy as np
from baselines import PLANT_KEYS  # same folder: the scripts run with it on sys.path
from numba import njit, prange

#: columns of ``closed_loop``'s result
OUTPUTS = ("inductor_current", "capacitor_voltage", "itae", "duty_variation", "peak_error")
#: columns of the per-lane plant table: the numpy baseline's plant keys and the input
PLANT_COLUMNS = (*PLANT_KEYS, "input_voltage")
_EPS = 1e-9


def _make_kernel(F):
    """The kernel with every constant in dtype ``F`` (so float32 stays float32)."""
    zero, half, one, two, six = F(0.0), F(0.5), F(1.0), F(2.0), F(6.0)
    eps, vmin = F(_EPS), F(1e-3)

    @njit(inline="always", fastmath=False)
    def derivative(i_l, v_c, d, v_in, r, inv_r, inv_l, inv_c, inv_lf, fsw, r_l, r_c, r_on, v_d):
        # BoostAveraged._averaged + derivative, term by term
        ccm = one - d
        v_on = v_in - i_l * (r_l + r_on)
        esr = r / (r + r_c)
        v_off = v_in - i_l * r_l - v_d
        v_off = v_off - esr * (v_c + r_c * i_l)
        half_peak = half * v_in * d * inv_lf
        d2_state = i_l * (one / max(half_peak, eps)) - d
        dcm = (v_off < zero) and (d2_state < ccm) and (d * v_on < -ccm * v_off)
        if dcm:
            i_diode = max(d2_state, zero) * half_peak
            d2_qs = d * v_on / max(-v_off, eps)
            di = (half_peak * (d + d2_qs) - i_l) * fsw
        else:
            i_diode = ccm * i_l
            di = (d * v_on + ccm * v_off) * inv_l
        if i_l <= zero and di < zero:
            di = zero
        v_o = esr * (v_c + r_c * i_diode)
        dv = (i_diode - v_o * inv_r) * inv_c
        return di, dv

    @njit(parallel=True, fastmath=False)
    def kernel(plant, gains, x0, load, tau, ref, r_nom, i_max, duty_max, dt, divergence):
        n = plant.shape[0]
        n_periods = load.shape[0]
        out = np.empty((n, len(OUTPUTS)), dtype=plant.dtype)
        h, h2, h6 = dt, half * dt, dt / six
        abs_ref = abs(ref)
        for j in prange(n):
            ind, cap, fsw = plant[j, 0], plant[j, 1], plant[j, 2]
            r_l, r_c, r_on, v_d, v_in = (
                plant[j, 3],
                plant[j, 4],
                plant[j, 5],
                plant[j, 6],
                plant[j, 7],
            )
            inv_l, inv_c, inv_lf = one / ind, one / cap, one / (ind * fsw)
            kv, big_k, phi = gains[j, 0], gains[j, 1], gains[j, 2]
            i_l, v_c = x0[j, 0], x0[j, 1]
            itae, variation, peak = zero, zero, zero
            u_prev = zero
            diverged = False
            ff = ref * ref / (r_nom * v_in)  # the template's feed-forward term
            for k in range(n_periods):
                r = load[k]
                inv_r = one / r
                # measure: v_out = R / (R + r_C) v_C
                y = r / (r + r_c) * v_c
                # SMCBoundaryLayer.__call__ and boost_equivalent_duty
                i_ref = min(max(ff + kv * (ref - y), zero), i_max)
                s = i_l - i_ref
                u_cmd = (
                    one
                    - max(v_in, vmin) / max(max(y, zero), vmin)
                    - big_k * min(max(s / phi, -one), one)
                )
                if not np.isfinite(u_cmd):
                    u_cmd = zero
                u = min(max(u_cmd, zero), duty_max)
                # metrics (RunAccumulator.update)
                rel = (y - ref) / abs_ref
                finite = np.isfinite(rel)
                a = abs(rel) if finite else two * divergence
                itae += tau[k] * a * dt
                if k > 0:
                    variation += abs(u - u_prev)
                peak = max(peak, a)
                u_prev = u
                diverged = diverged or (not finite) or a > divergence
                # RK4, one step (gencontrol_jax.integrators.RK4)
                a1, b1 = derivative(
                    i_l, v_c, u, v_in, r, inv_r, inv_l, inv_c, inv_lf, fsw, r_l, r_c, r_on, v_d
                )
                a2, b2 = derivative(
                    i_l + h2 * a1,
                    v_c + h2 * b1,
                    u,
                    v_in,
                    r,
                    inv_r,
                    inv_l,
                    inv_c,
                    inv_lf,
                    fsw,
                    r_l,
                    r_c,
                    r_on,
                    v_d,
                )
                a3, b3 = derivative(
                    i_l + h2 * a2,
                    v_c + h2 * b2,
                    u,
                    v_in,
                    r,
                    inv_r,
                    inv_l,
                    inv_c,
                    inv_lf,
                    fsw,
                    r_l,
                    r_c,
                    r_on,
                    v_d,
                )
                a4, b4 = derivative(
                    i_l + h * a3,
                    v_c + h * b3,
                    u,
                    v_in,
                    r,
                    inv_r,
                    inv_l,
                    inv_c,
                    inv_lf,
                    fsw,
                    r_l,
                    r_c,
                    r_on,
                    v_d,
                )
                i_next = i_l + h6 * (a1 + two * a2 + two * a3 + a4)
                v_next = v_c + h6 * (b1 + two * b2 + two * b3 + b4)
                i_next = max(i_next, zero)  # project: the diode blocks reverse current
                diverged = diverged or not (np.isfinite(i_next) and np.isfinite(v_next))
                if not diverged:
                    i_l, v_c = i_next, v_next
            out[j, 0], out[j, 1], out[j, 2] = i_l, v_c, itae
            out[j, 3], out[j, 4] = variation, peak
        return out

    return kernel


_KERNELS = {
    np.dtype(np.float32): _make_kernel(np.float32),
    np.dtype(np.float64): _make_kernel(np.float64),
}


def closed_loop(
    plant,
    gains,
    x0,
    load,
    tau,
    ref,
    r_nom,
    i_max,
    duty_max,
    dt,
    divergence=10.0,
    *,
    dtype=np.float64,
):
    """Simulate every lane; returns ``[lanes, len(OUTPUTS)]``.

    **Arguments:** ``plant`` ``[lanes, 8]`` (``PLANT_COLUMNS``, SI), ``gains``
    ``[lanes, 3]`` (``kv`` A/V, ``K``, ``phi`` A), ``x0`` ``[lanes, 2]`` (A, V),
    ``load`` and ``tau`` ``[periods]`` (load resistance in ohm, time since the segment
    start in s), scalars ``ref`` (V), ``r_nom`` (ohm), ``i_max`` (A), ``duty_max``,
    ``dt`` (s), ``divergence`` (|e| / |ref| that counts as diverged).
    """
    dtype = np.dtype(dtype)
    f = dtype.type
    arr = [np.ascontiguousarray(a, dtype) for a in (plant, gains, x0, load, tau)]
    scal = [f(v) for v in (ref, r_nom, i_max, duty_max, dt, divergence)]
    return _KERNELS[dtype](*arr, *scal)


def lane_inputs(problem, controllers):
    """``closed_loop``'s arguments for every (batch member, particle) lane of a swarm.

    ``problem`` is a ``gencontrol_jax.tuning.Problem`` on the averaged boost (one member
    or an uncertainty batch sharing its load schedule and segments), ``controllers`` a
    batch of ``SMCBoundaryLayer`` (gains ``[particles]``). Lanes are member-major, as the
    JAX swarm cost nests them (members outside, particles inside).
    """
    import jax.numpy as jnp

    from gencontrol_jax.metrics import SegmentTable
    from gencontrol_jax.simulation import initial_state

    kv, big_k, phi = (
        np.atleast_1d(np.asarray(getattr(controllers, g))) for g in ("kv", "K", "phi")
    )
    n_particles = kv.shape[0]
    rows, x0s = [], []
    load = tau = None
    for i in range(problem.batch_size):
        plant, scenario = problem.member(i)
        k = jnp.arange(scenario.n_periods)
        member_load = np.broadcast_to(
            np.asarray(scenario.exogenous["load_resistance"].at(k), np.float64), k.shape
        )
        member_tau = np.asarray(SegmentTable.from_scenario(scenario, problem.metrics).tau)
        v_in = np.broadcast_to(
            np.asarray(scenario.exogenous["input_voltage"].at(k), np.float64), k.shape
        )
        if not np.all(v_in == v_in[0]):
            raise ValueError("lane_inputs: the numba baseline takes a constant input voltage")
        if load is None:
            load, tau = member_load, member_tau
        elif not (np.array_equal(load, member_load) and np.array_equal(tau, member_tau)):
            raise ValueError("lane_inputs: batch members must share the load schedule")
        row = [float(np.asarray(getattr(plant, c))) for c in PLANT_COLUMNS[:-1]] + [v_in[0]]
        rows.append(np.tile(row, (n_particles, 1)))
        x0s.append(
            np.tile(np.asarray(initial_state(plant, scenario), np.float64), (n_particles, 1))
        )
    lo, hi = plant.input_bounds()
    if lo != 0.0:
        raise ValueError("lane_inputs: the numba baseline clips the duty at 0")
    gains = np.tile(np.stack([kv, big_k, phi], axis=1), (problem.batch_size, 1))
    return (
        np.concatenate(rows),
        gains,
        np.concatenate(x0s),
        load,
        tau,
        float(np.asarray(scenario.reference.at(0))),
        float(controllers.r_nom),
        float(controllers.i_max),
        float(hi),
        float(scenario.control_period),
        float(problem.metrics.divergence),
    )
