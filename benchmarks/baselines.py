"""Per-particle reference loops (numpy RK4 and scipy solve_ivp) for the throughput benchmark.

The same closed loop as the JAX hot path: the averaged boost (CCM/DCM, parasitics)
of ``gencontrol_jax.plants.boost`` and the boundary-layer SMC template, sampled
every control period with a ZOH duty, written the way one would without JAX: one
particle at a time, a Python loop over control periods. ``tests/test_baselines.py``
checks they produce the same trajectory as the JAX simulator, so the speed-up is
measured on the same computation.
"""

import numpy as np
from scipy.integrate import solve_ivp


def boost_derivative(x, d, p, vin, r):
    """Averaged boost vector field (numpy), same equations as ``BoostAveraged``."""
    i_l, v_c = x
    esr = r / (r + p["capacitor_esr"])
    v_o_off = esr * (v_c + p["capacitor_esr"] * i_l)
    v_off = vin - i_l * p["inductor_resistance"] - p["diode_drop"] - v_o_off
    ccm = 1.0 - d
    half_peak = 0.5 * vin * d / (p["inductance"] * p["switching_frequency"])
    d_dcm = i_l / max(half_peak, 1e-9) - d
    dcm = (v_off < 0) and (d_dcm < ccm)
    d2 = max(d_dcm, 0.0) if dcm else ccm
    i_diode = d2 * half_peak if dcm else ccm * i_l
    v_o = esr * (v_c + p["capacitor_esr"] * i_diode)
    v_on = vin - i_l * (p["inductor_resistance"] + p["switch_resistance"])
    di = (d * v_on + d2 * v_off) / p["inductance"]
    if i_l <= 0 and di < 0:
        di = 0.0
    dv = (i_diode - v_o / r) / p["capacitance"]
    return np.array([di, dv])


def smc_boundary_layer(meas, ref, g):
    v, i_l, vin = meas
    i_ref = np.clip(ref**2 / (g["r_nom"] * vin) + g["kv"] * (ref - v), 0.0, g["i_max"])
    s = i_l - i_ref
    return 1.0 - vin / max(v, 1e-3) - g["K"] * np.clip(s / g["phi"], -1.0, 1.0)


def _signals(k, sched, dt):
    t = k * dt
    r = sched["load"][0][1]
    for t0, val in sched["load"]:
        if t >= t0 - 1e-12:
            r = val
    return sched["vin"], r


def numpy_loop(p, g, sched, n_periods, dt, x0):
    """One particle, RK4 at one step per control period. Returns outputs per period."""
    x = np.array(x0, dtype=float)
    ys = np.empty(n_periods)
    for k in range(n_periods):
        vin, r = _signals(k, sched, dt)
        v_out = r / (r + p["capacitor_esr"]) * x[1]
        ys[k] = v_out
        d = float(np.clip(smc_boundary_layer((v_out, x[0], vin), sched["ref"], g), 0.0, 0.95))
        k1 = boost_derivative(x, d, p, vin, r)
        k2 = boost_derivative(x + 0.5 * dt * k1, d, p, vin, r)
        k3 = boost_derivative(x + 0.5 * dt * k2, d, p, vin, r)
        k4 = boost_derivative(x + dt * k3, d, p, vin, r)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        x[0] = max(x[0], 0.0)
    return ys


def boost_rhs(t, y, d, p, vin, r):
    return boost_derivative(y, d, p, vin, r)


def scipy_loop(p, g, sched, n_periods, dt, x0, rtol=1e-6, atol=1e-6):
    """One particle, ``solve_ivp`` (RK45) over each control period with the ZOH duty."""
    x = np.array(x0, dtype=float)
    ys = np.empty(n_periods)
    for k in range(n_periods):
        vin, r = _signals(k, sched, dt)
        v_out = r / (r + p["capacitor_esr"]) * x[1]
        ys[k] = v_out
        d = float(np.clip(smc_boundary_layer((v_out, x[0], vin), sched["ref"], g), 0.0, 0.95))
        sol = solve_ivp(boost_rhs, (0.0, dt), x, args=(d, p, vin, r), rtol=rtol, atol=atol)
        x = sol.y[:, -1]
        x[0] = max(x[0], 0.0)
    return ys


PLANT_KEYS = (
    "inductance",
    "capacitance",
    "switching_frequency",
    "inductor_resistance",
    "capacitor_esr",
    "switch_resistance",
    "diode_drop",
)


def paper_case_inputs(nominal: dict, controller):
    """``(plant params, gains, schedule, x0)`` of the paper case for the loops above."""
    p = {k: float(nominal[k]) for k in PLANT_KEYS}
    g = {
        "kv": float(controller.kv),
        "K": float(controller.K),
        "phi": float(controller.phi),
        "r_nom": controller.r_nom,
        "i_max": controller.i_max,
    }
    sched = {"ref": 100.0, "vin": 50.0, "load": [(0.0, 50.0), (0.25, 100.0), (0.5, 50.0)]}
    return p, g, sched, [0.0, 50.0]
