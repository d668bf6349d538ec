"""Metric definitions: analytic responses, and online == trajectory-based."""

import numpy as np
import pytest
from _toy_plants import SecondOrder

import gencontrol_jax as gc
from gencontrol_jax.controllers import OpenLoop, gain, templates_for
from gencontrol_jax.metrics import MetricsConfig, metrics_from_trajectory


def step_response(zeta, *, t_end=5.0, dt=1e-3, bands=(0.02,)):
    plant = SecondOrder(omega=10.0, zeta=zeta)
    sc = gc.Scenario.build(t_end=t_end, control_period=dt, reference=1.0, exogenous={})
    cfg = MetricsConfig(settling_bands=bands)
    return plant, sc, gc.simulate(plant, OpenLoop(duty=gain(1.0)), sc, record=True, config=cfg)


@pytest.mark.parametrize("zeta", [0.2, 0.5])
def test_underdamped_step_overshoot_and_settling(zeta):
    _, _sc, res = step_response(zeta, bands=(0.02, 0.05))
    m = res.metrics
    expected_os = np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2))
    assert float(m.overshoot[0]) == pytest.approx(expected_os, rel=1e-2)
    # last exit from the band, checked against the recorded trajectory directly
    y = np.asarray(res.trajectory["output"])
    t = np.asarray(res.trajectory["time"])
    for b, band in enumerate((0.02, 0.05)):
        outside = np.flatnonzero(np.abs(y - 1.0) > band)
        assert float(m.settling_time[0, b]) == pytest.approx(t[outside[-1]] + 1e-3, abs=1e-6)
    assert float(m.settling_time[0, 0]) > float(m.settling_time[0, 1])
    assert bool(m.settled[0, 0])
    assert float(m.steady_state_error[0]) < 1e-3
    # the classic envelope estimate of 2 % settling, 4 / (zeta w), within a period of ringing
    assert float(m.settling_time[0, 0]) == pytest.approx(4 / (zeta * 10), abs=2 * np.pi / 10)


def test_unsettled_run_is_flagged():
    _, _, res = step_response(0.05, t_end=0.5)
    assert not bool(res.metrics.settled[0, 0])
    assert float(res.metrics.settling_time[0, 0]) == pytest.approx(0.5, abs=1e-9)


def test_divergence_is_finite_and_flagged():
    plant = SecondOrder(omega=10.0, zeta=-0.5)  # unstable
    sc = gc.Scenario.build(t_end=3.0, control_period=1e-3, reference=1.0, exogenous={})
    res = gc.simulate(plant, OpenLoop(duty=gain(1.0)), sc)
    assert bool(res.metrics.diverged)
    leaves = [np.asarray(v) for v in vars(res.metrics).values()]
    assert all(np.all(np.isfinite(v)) for v in leaves)
    j = gc.Objective().cost(res.metrics, np.array([3.0]), sc.n_periods)
    assert np.isfinite(float(j)) and float(j) >= 1000


@pytest.mark.parametrize("name", sorted(templates_for("BoostAveraged")))
def test_online_metrics_match_trajectory(paper, nominal, name):
    plant, scenario = paper
    ctrl = gc.get_template(name).default(nominal)
    res = gc.simulate(plant, ctrl, scenario, record=True)
    online = res.metrics
    offline = metrics_from_trajectory(res.trajectory, scenario)
    dt = scenario.control_period
    for field in ("overshoot", "undershoot", "steady_state_error"):
        np.testing.assert_allclose(
            getattr(online, field), getattr(offline, field), rtol=1e-4, atol=1e-6, err_msg=field
        )
    np.testing.assert_allclose(online.settling_time, offline.settling_time, atol=1.01 * dt)
    np.testing.assert_array_equal(online.settled, offline.settled)
    for field in ("itae", "duty_variation", "peak_current"):
        np.testing.assert_allclose(
            float(getattr(online, field)), getattr(offline, field), rtol=1e-3, err_msg=field
        )
    assert float(online.saturation_time) == pytest.approx(offline.saturation_time, abs=dt)
    assert bool(online.diverged) == offline.diverged


def test_paper_case_segments(paper):
    _, scenario = paper
    assert scenario.segment_starts == (0, 5000, 10000)
    assert scenario.reference_steps == (True, False, False)


def test_spec_check_and_objective_terms(paper, nominal):
    plant, scenario = paper
    res = gc.simulate(plant, gc.get_template("smc").default(nominal), scenario)
    spec = gc.Spec()
    check = spec.check(res.metrics)
    assert set(check) == {"overshoot", "steady_state_error", "stable"}
    assert check["steady_state_error"]["passed"] == (
        float(np.max(res.metrics.steady_state_error)) < 0.02
    )
    obj = gc.Objective()
    terms = obj.terms(res.metrics, np.array([0.25, 0.25, 0.25]), scenario.n_periods)
    j = obj.cost(res.metrics, np.array([0.25, 0.25, 0.25]), scenario.n_periods)
    assert float(j) == pytest.approx(sum(float(v) for v in terms.values()), rel=1e-6)
    # standard SMC chatters: the chattering term dominates
    assert float(terms["chattering"]) > 5 * float(terms["overshoot"])
    with pytest.raises(ValueError, match="overshoot"):
        gc.Spec(overshoot=-0.05)
    with pytest.raises(ValueError, match="aggregate"):
        gc.Objective(aggregate="median")
