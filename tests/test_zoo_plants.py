"""Physics of the zoo's physical plants against hand-computed steady states."""

import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from _toy_plants import ConstantInput

import gencontrol_jax as gc
from gencontrol_jax.config import ConfigError, build_config, load_config
from gencontrol_jax.controllers import gain
from gencontrol_jax.plants import (
    PMSM,
    BoostCPLAveraged,
    BoostCPLSwitched,
    BuckBoostAveraged,
    BuckBoostSwitched,
    DCMotor,
)
from gencontrol_jax.scenario import Scenario

CONFIGS = Path(gc.__file__).parent / "configs"


def _run(plant, u, t_end, dt, exo, reference, integrator=gc.RK4()):
    # the reference only sets the metrics' scale (a far-off output counts as diverged)
    sc = Scenario.build(t_end=t_end, control_period=dt, reference=reference, exogenous=exo)
    res = gc.simulate(plant, ConstantInput(u=gain(u)), sc, record=True, integrator=integrator)
    return res.trajectory, sc


def _motor():
    return DCMotor(
        resistance=1.0,
        inductance=2e-3,
        torque_constant=0.05,
        inertia=1e-4,
        friction=1e-5,
        voltage_limit=24.0,
        current_limit=8.0,
    )


def _pmsm():
    return PMSM(
        resistance=0.5,
        inductance_d=1.2e-3,
        inductance_q=1.4e-3,
        flux_linkage=0.02,
        inertia=5e-5,
        friction=1e-5,
    )


def test_dc_motor_steady_state_by_hand():
    m = _motor()
    u, tl = 12.0, 0.05
    traj, _ = _run(m, u, 3.0, 1e-4, {"load_torque": tl}, reference=200.0)
    # 0 = u - R i - K w, 0 = K i - B w - T  ->  w = (K u - R T) / (R B + K^2)
    w_exact = (0.05 * u - 1.0 * tl) / (1.0 * 1e-5 + 0.05**2)
    i_exact = (1e-5 * w_exact + tl) / 0.05
    assert traj["state"][-1, 1] == pytest.approx(w_exact, rel=1e-4)
    assert traj["state"][-1, 0] == pytest.approx(i_exact, rel=1e-3)
    assert m.steady_state(w_exact, tl)[0] == pytest.approx(u, rel=1e-5)


def test_dc_motor_limits_are_named():
    with pytest.raises(ValueError, match="inertia must be > 0"):
        DCMotor(resistance=1.0, inductance=1e-3, torque_constant=0.05, inertia=-1.0)
    m = _motor()
    sc = Scenario.build(
        t_end=0.1, control_period=1e-4, reference=300.0, exogenous={"load_torque": 0.5}
    )
    with pytest.raises(ValueError, match="beyond the current limit 8 A"):
        sc.check(m)


def test_pmsm_current_loop_and_steady_speed_by_hand():
    p = PMSM(
        resistance=0.5,
        inductance_d=1.2e-3,
        inductance_q=1.4e-3,
        flux_linkage=0.02,
        inertia=5e-5,
        friction=1e-3,  # mechanical time constant J / B = 50 ms
    )
    iq, tl = 2.0, 0.04  # 1.5 p psi i_q - T = B w at w = 200 rad/s (below base speed)
    traj, _ = _run(p, iq, 1.0, 1e-5, {"load_torque": tl}, reference=200.0)
    x = traj["state"]
    t = traj["time"]
    # pole-zero cancellation: i_q follows i_q* as a first-order lag at the bandwidth
    k = round(1.0 / p.current_bandwidth / 1e-5)
    assert x[k, 1] == pytest.approx(iq * (1 - np.exp(-t[k] * p.current_bandwidth)), rel=0.02)
    # steady state: i_d = 0, i_q = i_q*, 1.5 p psi i_q - B w - T = 0
    kt = 1.5 * 4 * 0.02
    assert p.torque_constant() == pytest.approx(kt)
    assert x[-1, 0] == pytest.approx(0.0, abs=1e-4)
    assert x[-1, 1] == pytest.approx(iq, rel=1e-4)
    assert x[-1, 2] == pytest.approx((kt * iq - tl) / 1e-3, rel=1e-3)
    i_q, v_d, v_q = p.steady_state(200.0, tl)
    assert i_q == pytest.approx(iq, rel=1e-5) and v_q == pytest.approx(0.5 * iq + 800 * 0.02)
    assert v_d == pytest.approx(-800 * 1.4e-3 * iq)  # -w_e L_q i_q


def test_pmsm_voltage_limit_caps_the_speed():
    p = _pmsm()
    sc = Scenario.build(
        t_end=0.1, control_period=1e-4, reference=2000.0, exogenous={"load_torque": 0.0}
    )
    with pytest.raises(ValueError, match="field weakening is not modelled"):
        sc.check(p)


@pytest.mark.parametrize("cls", [BoostCPLAveraged, BoostCPLSwitched])
def test_constant_power_load_steady_state_by_hand(cls):
    # averaged balance with r_L: 0 = V_in - r i - (1 - D) v, 0 = (1 - D) i - P / v, so
    # (1 - D) v^2 - V_in v + r P / (1 - D) = 0 (larger root: the stable branch). Without
    # r_L the open-loop LC with a constant-power load oscillates (negative resistance);
    # r_L = 0.1 ohm > L / (C R_eq) damps it.
    d, vin, p_load, r = 0.5, 50.0, 200.0, 0.1
    plant = cls(
        inductance=1e-3, capacitance=1100e-6, switching_frequency=20e3, inductor_resistance=r
    )
    traj, _ = _run(
        plant, d, 1.0, 5e-5, {"input_voltage": vin, "load_power": p_load}, reference=100.0
    )
    v_exact = (vin + np.sqrt(vin**2 - 4 * r * p_load)) / (2 * (1 - d))
    i_exact = p_load / ((1 - d) * v_exact)
    v = traj["output"][-2000:]
    i = traj["state"][-2000:, 0]
    assert np.ptp(v) < 0.5  # settled (ripple only)
    assert np.mean(v) == pytest.approx(v_exact, rel=2e-3)
    if cls is BoostCPLSwitched:  # sampled as the switch turns on: the ripple's valley
        i_exact -= vin * d / (20e3 * 1e-3) / 2
    assert np.mean(i) == pytest.approx(i_exact, rel=1e-2)
    # the load's current falls as its voltage rises: R_eq = v^2 / P
    w = {"input_voltage": vin, "load_power": p_load}
    r_eq = plant._resistive(jnp.array([4.0, 100.0]), w)["load_resistance"]
    assert float(r_eq) == pytest.approx(50.0)


def test_constant_power_load_with_a_parallel_resistance():
    """100 W constant power beside a 200 ohm resistance at 100 V: 1.5 A out, so an ideal
    boost from 50 V draws i_L = 150 W / 50 V = 3 A; R_eq = 1 / (P / v^2 + 1 / R_p)."""
    plant = BoostCPLAveraged(
        inductance=1e-3, capacitance=1100e-6, switching_frequency=20e3, parallel_resistance=200.0
    )
    w = {"input_voltage": jnp.asarray(50.0), "load_power": jnp.asarray(100.0)}
    r_eq = plant._resistive(jnp.array([3.0, 100.0]), w)["load_resistance"]
    assert float(r_eq) == pytest.approx(1 / (100 / 100**2 + 1 / 200))
    x, d = plant.equilibrium(100.0, w, 5e-5)
    assert float(x[0]) == pytest.approx(3.0, rel=1e-4)
    assert float(d) == pytest.approx(0.5, rel=1e-4)
    table = dict(inductance=1e-3, capacitance=1100e-6, switching_frequency=20e3)
    cfg = build_config({"plant": {"type": "boost_cpl", "parallel_resistance": 200.0, **table}})
    assert float(cfg.plant.parallel_resistance) == 200.0
    assert gc.nominal_values(cfg.plant, cfg.scenario)["load_resistance"] == pytest.approx(
        1 / (100 / 100**2 + 1 / 200)
    )


def test_dcm_averaged_model_against_the_switched_model():
    """Light load (DCM) open loop at D = 0.3: the reduced-order averaged DCM model and the
    switched model (diode turn-off located inside the off-interval) reach the
    hand-computed conversion ratio M = (1 + sqrt(1 + 4 D^2 / K)) / 2, K = 2 L / (R T):
    83.63 V at 500 ohm and 104.06 V after a step to 1000 ohm, and agree sample by
    sample through the load step."""
    avg = gc.BoostAveraged(inductance=1e-3, capacitance=100e-6, switching_frequency=20e3)
    sc = Scenario.build(
        t_end=0.6,
        control_period=5e-5,
        reference=100.0,
        exogenous={"input_voltage": 50.0, "load_resistance": [(0.0, 500.0), (0.3, 1000.0)]},
    )
    ctrl = ConstantInput(u=gain(0.3))
    ya = np.asarray(gc.simulate(avg, ctrl, sc, record=True).trajectory["output"])
    ys = np.asarray(
        gc.simulate(
            avg.switched(), ctrl, sc, record=True, integrator=gc.RK4(substeps=2)
        ).trajectory["output"]
    )
    for r, k in ((500.0, 5999), (1000.0, 11999)):
        m = (1 + np.sqrt(1 + 4 * 0.09 * r * 50e-6 / 2e-3)) / 2
        assert ya[k] == pytest.approx(50 * m, rel=1e-3), r
        assert ys[k] == pytest.approx(50 * m, rel=1e-3), r
    assert 50 * (1 + np.sqrt(1 + 4 * 0.09 * 500 * 50e-6 / 2e-3)) / 2 == pytest.approx(
        83.63, abs=0.01
    )
    # through the start-up tail and the load step: the two models agree to 0.1 %
    assert np.max(np.abs(ya[1000:] - ys[1000:]) / ya[1000:]) < 1e-3


def test_constant_power_load_without_damping_is_unstable_open_loop():
    plant = BoostCPLAveraged(inductance=1e-3, capacitance=1100e-6, switching_frequency=20e3)
    traj, _ = _run(
        plant, 0.5, 1.0, 5e-5, {"input_voltage": 50.0, "load_power": 200.0}, reference=100.0
    )
    # the oscillation does not decay (it grows into a limit cycle)
    assert np.ptp(traj["output"][-2000:]) > 5.0


def test_constant_power_load_errors_are_named():
    plant = BoostCPLAveraged(inductance=1e-3, capacitance=1100e-6, switching_frequency=20e3)
    sc = Scenario.build(
        t_end=0.1,
        control_period=5e-5,
        reference=100.0,
        exogenous={"input_voltage": 50.0, "load_power": -5.0},
    )
    with pytest.raises(ValueError, match="load_power must be > 0 W"):
        sc.check(plant)
    with pytest.raises(ConfigError, match="can only step up"):
        build_config({"plant": {"type": "boost_cpl"}, "scenario": {"reference": 40.0}})


def _bb(cls, **kw):
    return cls(inductance=220e-6, capacitance=470e-6, switching_frequency=50e3, **kw)


@pytest.mark.parametrize("cls", [BuckBoostAveraged, BuckBoostSwitched])
def test_buck_boost_ccm_steady_state_by_hand(cls):
    # v = -D / (1 - D) V_in, i_L = |v| / (R (1 - D)); D = 2/3: -48 V, 6 A at 24 ohm
    d, vin, r = 2 / 3, 24.0, 24.0
    traj, _ = _run(_bb(cls), d, 0.2, 2e-5, {"input_voltage": vin, "load_resistance": r}, -48.0)
    v, i = traj["output"][-2000:], traj["state"][-2000:, 0]
    i_exact = 48.0 / (r * (1 - d))
    if cls is BuckBoostSwitched:  # sampled as the switch turns on: the ripple's valley
        i_exact -= vin * d / (50e3 * 220e-6) / 2
    assert np.mean(v) == pytest.approx(-48.0, rel=2e-3)
    assert np.mean(i) == pytest.approx(i_exact, rel=5e-3)


@pytest.mark.parametrize("cls", [BuckBoostAveraged, BuckBoostSwitched])
def test_buck_boost_dcm_steady_state_by_hand(cls):
    # light load: DCM, |v| = V_in D sqrt(R T / (2 L)) (K = 2 L / (R T) = 0.044 < (1 - D)^2)
    d, vin, r = 0.3, 24.0, 500.0
    v_exact = -vin * d * np.sqrt(r / (2 * 220e-6 * 50e3))
    # the switched model's current hits zero inside the off-interval: resolve it with substeps
    rk = gc.RK4(substeps=20 if cls is BuckBoostSwitched else 1)
    exo = {"input_voltage": vin, "load_resistance": r}
    traj, _ = _run(_bb(cls), d, 0.5, 2e-5, exo, v_exact, integrator=rk)
    assert np.mean(traj["output"][-2000:]) == pytest.approx(v_exact, rel=1e-2)
    assert np.min(traj["state"][:, 0]) >= 0.0  # the diode blocks reverse current


def test_buck_boost_right_half_plane_zero():
    # from steady state at D = 0.6, a duty step to 0.65: |v| first falls, then rises
    # (heavy load: the zero R (1 - D)^2 / (D L) = 7.3e3 rad/s is slow enough to see)
    plant = _bb(BuckBoostAveraged)
    vin, r, d0 = 24.0, 6.0, 0.6
    v0 = -d0 / (1 - d0) * vin
    x0 = [abs(v0) / (r * (1 - d0)), v0]
    sc = Scenario.build(
        t_end=0.05,
        control_period=2e-5,
        reference=v0,
        exogenous={"input_voltage": vin, "load_resistance": r},
        initial_state=x0,
    )
    res = gc.simulate(plant, ConstantInput(u=gain(0.65)), sc, record=True)
    v = np.abs(np.asarray(res.trajectory["output"]))
    assert np.min(v[1:10]) < v[0] - 0.01  # the wrong way first
    assert v[-1] == pytest.approx(0.65 / 0.35 * vin, rel=5e-3)  # then the new ratio


def test_buck_boost_refuses_a_positive_reference():
    sc = Scenario.build(
        t_end=0.01,
        control_period=2e-5,
        reference=12.0,
        exogenous={"input_voltage": 24.0, "load_resistance": 24.0},
    )
    with pytest.raises(ValueError, match="must be negative"):
        sc.check(_bb(BuckBoostAveraged))


@pytest.mark.parametrize("name", ["dc_motor", "pmsm", "boost_cpl", "buck_boost"])
def test_example_configs_load(name):
    cfg = load_config(CONFIGS / f"{name}.toml")
    assert cfg.batch is not None and cfg.design["start"] in gc.TEMPLATES


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "final"),
    [
        ("dc_motor", "MotorCascade"),
        ("pmsm", "PI"),
        ("boost_cpl", "CascadedPI"),
        ("buck_boost", "CascadedPI"),
    ],
)
def test_gencontrol_design_solves_the_example_config(tmp_path, name, final):
    out = tmp_path / name
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gencontrol_jax.cli",
            "design",
            str(CONFIGS / f"{name}.toml"),
            "--out",
            str(out),
            "--no-report",
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"best: {final}" in proc.stdout and "spec met" in proc.stdout, proc.stdout[-1500:]
