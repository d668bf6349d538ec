"""Metric definitions: hand-computed figures, analytic responses, online == trajectory-based."""

import jax
import numpy as np
import pytest
from _toy_plants import ConstantInput, ScriptedPlant, SecondOrder

import gencontrol_jax as gc
from gencontrol_jax.controllers import OpenLoop, gain, templates_for
from gencontrol_jax.metrics import Band, MetricsConfig, SegmentKind, metrics_from_trajectory

DT = 1e-3


def scripted_waveform():
    """A hand-made output with known figures (1 ms samples, three 100-sample segments).

    Start-up (r = 100 V, from 50 V): a ramp of 2.65 V/sample to 103 V at k = 20, down
    0.42 V/sample to 98.8 V at k = 30, up 0.12 V/sample to 100 V at k = 40, then flat.
    Load step at k = 100 (r = 100 V): down 0.6 V/sample to 97 V at k = 105, up
    0.3 V/sample to 100 V at k = 115, up 0.1 V/sample to 100.5 V at k = 120, then flat.
    Reference step at k = 200 to 110 V: a monotone first-order approach,
    110 - 9.5 exp(-(k - 200) / 5).
    """
    k = np.arange(300)
    y = np.empty(300)
    for i in k:
        if i <= 20:
            y[i] = 50 + 2.65 * i
        elif i <= 30:
            y[i] = 103 - 0.42 * (i - 20)
        elif i <= 40:
            y[i] = 98.8 + 0.12 * (i - 30)
        elif i < 100:
            y[i] = 100.0
        elif i <= 105:
            y[i] = 100 - 0.6 * (i - 100)
        elif i <= 115:
            y[i] = 97 + 0.3 * (i - 105)
        elif i <= 120:
            y[i] = 100 + 0.1 * (i - 115)
        elif i < 200:
            y[i] = 100.5
        else:
            y[i] = 110 - 9.5 * np.exp(-(i - 200) / 5)
    return k * DT, y


BANDS = (Band(0.02), Band(0.01), Band(0.5, absolute=True, unit="V"))


@pytest.fixture(scope="module")
def scripted():
    t, y = scripted_waveform()
    plant = ScriptedPlant(times=t, values=y)
    sc = gc.Scenario.build(
        t_end=0.3,
        control_period=DT,
        reference=[(0.0, 100.0), (0.2, 110.0)],
        exogenous={"load": [(0.0, 0.0), (0.1, 1.0)]},
        initial_state=[0.0, 0.0],
    )
    cfg = MetricsConfig(settling_bands=BANDS)
    res = gc.simulate(plant, ConstantInput(u=gain(0.0)), sc, record=True, config=cfg)
    return sc, cfg, res


def test_scripted_segments(scripted):
    sc, _, _ = scripted
    assert sc.segment_starts == (0, 100, 200)
    assert sc.segment_kinds == (
        SegmentKind.STARTUP,
        SegmentKind.DISTURBANCE,
        SegmentKind.REFERENCE_STEP,
    )


@pytest.mark.parametrize("source", ["online", "trajectory"])
def test_hand_computed_figures(scripted, source):
    sc, cfg, res = scripted
    m = res.metrics if source == "online" else metrics_from_trajectory(res.trajectory, sc, cfg)
    ms = 1e-3
    # start-up: 3 % overshoot; after first reaching 100 V (k = 19) it dips to 98.8 V: 1.2 %
    assert float(m.overshoot[0]) == pytest.approx(0.03, abs=1e-5)
    assert float(m.undershoot[0]) == pytest.approx(0.012, abs=1e-5)
    # 10 % (55 V) first at k = 2, 90 % (95 V) first at k = 17
    assert float(m.rise_time[0]) == pytest.approx(15 * ms, abs=1e-6)
    # last sample outside 2 %: k = 22 (102.16 V); 1 %: k = 31 (98.92 V); 0.5 V: k = 35
    np.testing.assert_allclose(np.asarray(m.settling_time[0]), [23 * ms, 32 * ms, 36 * ms])
    assert float(m.steady_state_error[0]) == pytest.approx(0.0, abs=1e-6)
    # load step: a 3 % dip, 0.5 % above the reference at the end, back in 2 % after k = 108
    assert float(m.peak_deviation[1]) == pytest.approx(0.03, abs=1e-5)
    assert float(m.undershoot[1]) == pytest.approx(0.03, abs=1e-5)
    assert float(m.overshoot[1]) == pytest.approx(0.005, abs=1e-5)
    assert float(m.steady_state_error[1]) == pytest.approx(0.005, abs=1e-5)
    assert float(m.settling_time[1, 0]) == pytest.approx(9 * ms, abs=1e-6)
    assert float(m.rise_time[1]) == 0.0
    # reference step, monotone approach from below: entering the band is not a dip
    assert float(m.overshoot[2]) == 0.0
    assert float(m.undershoot[2]) == pytest.approx(0.0, abs=1e-6)
    # 9.5 exp(-j / 5) > 2.2 V until j = 7
    assert float(m.settling_time[2, 0]) == pytest.approx(8 * ms, abs=1e-6)
    assert bool(np.all(m.settled[:, 0]))
    assert not bool(m.diverged)


def test_hand_computed_itae_and_summary(scripted):
    _, _, res = scripted
    _, y = scripted_waveform()
    r = np.where(np.arange(300) < 200, 100.0, 110.0)
    tau = (np.arange(300) % 100) * DT
    itae = np.sum(tau * np.abs(y - r) / r * DT)
    assert float(res.metrics.itae) == pytest.approx(itae, rel=1e-4)
    s = res.metrics.summary()
    assert s["overshoot"] == pytest.approx(0.03, abs=1e-5)  # start-up and reference steps only
    assert s["peak_deviation"] == pytest.approx(0.03, abs=1e-5)  # disturbances only
    assert s["recovery_time"] == pytest.approx(9e-3, abs=1e-6)
    assert s["settling_time"] == pytest.approx(23e-3, abs=1e-6)


def test_spec_limits_per_segment_kind_and_band(scripted):
    _, _, res = scripted
    m = res.metrics
    spec = gc.Spec(
        overshoot=[
            {"limit": 0.02, "segments": "startup"},
            {"limit": 0.01, "segments": "reference_step"},
        ],
        steady_state_error=0.01,
        peak_deviation=0.025,
        settling_time={"limit": 0.03, "band": "1 %", "segments": "startup"},
        recovery_time=gc.Limit(0.01, band=0.02),
    )
    check = spec.check(m)
    assert check["overshoot[startup]"]["value"] == pytest.approx(0.03, abs=1e-5)
    assert not check["overshoot[startup]"]["passed"]
    assert check["overshoot[reference_step]"]["passed"]
    assert not check["peak_deviation"]["passed"]  # 3 % > 2.5 %
    assert check["steady_state_error"]["passed"]  # 0.5 % < 1 %
    # 1 %-band start-up settling is 32 ms > 30 ms; recovery to 2 % is 9 ms < 10 ms
    assert check["settling_time[startup, 1 %]"]["value"] == pytest.approx(0.032, abs=1e-6)
    assert not check["settling_time[startup, 1 %]"]["passed"]
    assert check["recovery_time"]["passed"]
    assert "1 % band" in check["settling_time[startup, 1 %]"]["text"]
    # an absolute band, in the output's unit
    spec = gc.Spec(settling_time={"limit": 0.035, "band": "0.5 V", "segments": "startup"})
    assert spec.check(m)["settling_time[startup, 0.5 V]"]["value"] == pytest.approx(0.036, abs=1e-6)


def test_spec_rejects_bad_limits():
    with pytest.raises(ValueError, match="overshoot"):
        gc.Spec(overshoot=-0.05)
    with pytest.raises(ValueError, match="segments"):
        gc.Spec(overshoot={"limit": 0.05, "segments": "startup_and_more"})
    with pytest.raises(ValueError, match="band"):
        gc.Spec(overshoot={"limit": 0.05, "band": 0.02})
    with pytest.raises(ValueError, match="whole-run"):
        gc.Spec(peak_current={"limit": 5.0, "segments": "startup"})
    with pytest.raises(ValueError, match="relative band"):
        gc.Spec(settling_time={"limit": 0.1, "band": 2.0})
    with pytest.raises(ValueError, match="steady_window"):
        gc.Spec(steady_window=0.0)
    with pytest.raises(ValueError, match="aggregate"):
        gc.Objective(aggregate="median")


def diverging_loop():
    """A scripted plant whose state turns NaN at 0.05 s while its output stays finite,
    its scenario and a constant-input controller."""
    t, y = scripted_waveform()
    plant = ScriptedPlant(times=t, values=y, nan_after=0.05)
    sc = gc.Scenario.build(
        t_end=0.3,
        control_period=DT,
        reference=100.0,
        exogenous={"load": 0.0},
        initial_state=[0.0, 0.0],
    )
    return plant, sc, ConstantInput(u=gain(0.0))


def test_non_finite_state_is_divergence():
    """A state that turns NaN while the measured output stays finite is diverged."""
    plant, sc, ctrl = diverging_loop()
    res = gc.simulate(plant, ctrl, sc, record=True)
    assert bool(res.metrics.diverged)
    assert metrics_from_trajectory(res.trajectory, sc).diverged
    assert not gc.Spec().passed(res.metrics)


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
    # undershoot after overshoot: the first trough below 1, exp(-2 zeta pi / sqrt(1 - z^2))
    trough = np.exp(-2 * zeta * np.pi / np.sqrt(1 - zeta**2))
    assert float(m.undershoot[0]) == pytest.approx(trough, rel=2e-2, abs=1e-4)


def test_monotone_first_order_has_no_undershoot():
    """The artefact of the old definition: the first sample inside the band on a
    monotone approach read as undershoot."""
    _, _, res = step_response(1.5, t_end=3.0)
    m = res.metrics
    assert float(m.overshoot[0]) == 0.0
    assert float(m.undershoot[0]) == 0.0
    assert float(m.settling_time[0, 0]) > 0.1


def test_unsettled_run_is_flagged():
    _, _, res = step_response(0.05, t_end=0.5)
    assert not bool(res.metrics.settled[0, 0])
    assert float(res.metrics.settling_time[0, 0]) == pytest.approx(0.5, abs=1e-9)


def test_divergence_is_finite_and_flagged():
    plant = SecondOrder(omega=10.0, zeta=-0.5)  # unstable
    sc = gc.Scenario.build(t_end=3.0, control_period=1e-3, reference=1.0, exogenous={})
    res = gc.simulate(plant, OpenLoop(duty=gain(1.0)), sc)
    assert bool(res.metrics.diverged)
    leaves = [np.asarray(v) for v in vars(res.metrics).values() if not isinstance(v, tuple)]
    assert all(np.all(np.isfinite(v)) for v in leaves)
    j = gc.Objective().cost(res.metrics)
    assert np.isfinite(float(j)) and float(j) >= 1000


@pytest.mark.parametrize("name", sorted(templates_for(gc.BoostAveraged)))
def test_online_metrics_match_trajectory(paper, nominal, name):
    plant, scenario, _ = paper
    ctrl = gc.get_template(name).default(nominal)
    cfg = MetricsConfig(settling_bands=(0.02, 0.01, "0.5 V"))
    res = gc.simulate(plant, ctrl, scenario, record=True, config=cfg)
    online = res.metrics
    offline = metrics_from_trajectory(res.trajectory, scenario, cfg)
    dt = scenario.control_period
    for field in ("overshoot", "undershoot", "peak_deviation", "steady_state_error"):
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
    _, scenario, _ = paper
    assert scenario.segment_starts == (0, 5000, 10000)
    assert scenario.reference_steps == (True, False, False)
    assert scenario.segment_kinds[1:] == (SegmentKind.DISTURBANCE,) * 2


def test_spec_check_and_objective_terms(paper, nominal):
    plant, scenario, _ = paper
    res = gc.simulate(plant, gc.get_template("smc").default(nominal), scenario)
    spec = gc.Spec()
    check = spec.check(res.metrics)
    assert set(check) == {"overshoot", "peak_deviation", "steady_state_error", "stable"}
    assert check["steady_state_error"]["passed"] == (
        float(np.max(res.metrics.steady_state_error)) < 0.02
    )
    obj = gc.Objective()
    terms = obj.terms(res.metrics)
    j = obj.cost(res.metrics)
    assert float(j) == pytest.approx(sum(float(v) for v in terms.values()), rel=1e-6)
    # standard SMC chatters: the chattering term dominates
    assert float(terms["chattering"]) > 5 * float(terms["overshoot"])
    # a shape term with a limit is value / limit: 1.0 exactly at the bound
    os_ = float(np.max(res.metrics.overshoot[..., 0]))
    assert float(terms["overshoot"]) == pytest.approx(os_ / 0.05, rel=1e-6)
    assert float(terms["peak_deviation"]) == pytest.approx(
        float(np.max(res.metrics.peak_deviation[1:])) / 0.05, rel=1e-6
    )


def test_held_is_the_value_bit_for_bit():
    """``held`` (the kept operand of a carry's update, as a product XLA:CPU keeps with a
    blend, not a masked store) is the value itself in every bit: signed zeros, the
    smallest and largest normal floats, infinities, NaN, at every time of the table. A
    subnormal comes out as a zero of its sign on a CPU, as from every operation of
    XLA:CPU's (flush-to-zero): a value the loop computed never is one."""
    import jax.numpy as jnp

    from gencontrol_jax.metrics import SegmentTable, held

    f32 = np.float32
    info = np.finfo(f32)
    values = np.array(
        [0.0, -0.0, info.tiny, -info.tiny, 1.0, -3.5, info.max, -info.max, np.inf, -np.inf],
        dtype=f32,
    )
    values = np.concatenate([values, np.random.default_rng(0).standard_normal(64).astype(f32)])
    sc = gc.Scenario.build(
        t_end=0.03, control_period=1e-3, reference=1.0, exogenous={"load": [[0, 1], [0.01, 2]]}
    )
    taus = SegmentTable.from_scenario(sc, MetricsConfig()).tau.astype(f32)
    assert taus.min() == 0.0 and taus.max() > 0.0
    keep = jax.jit(held)
    for tau in taus:
        out = np.asarray(keep(jnp.asarray(values), jnp.asarray(tau)))
        assert np.array_equal(out.view(np.uint32), values.view(np.uint32)), tau
    assert np.isnan(np.asarray(keep(jnp.float32(np.nan), jnp.float32(0.5))))
    if jax.default_backend() != "cpu":
        return  # (the flush of subnormals below is XLA:CPU's)
    sub = np.array([info.smallest_subnormal, -info.smallest_subnormal], f32)
    flushed = np.asarray(keep(jnp.asarray(sub), jnp.float32(0.0)))
    assert np.array_equal(flushed.view(np.uint32), np.array([0.0, -0.0], f32).view(np.uint32))
    doubled = np.asarray(jax.jit(lambda a: a * 2.0)(sub))  # (any operation: flushed)
    assert np.array_equal(doubled.view(np.uint32), flushed.view(np.uint32))


def _without_held(monkeypatch):
    from gencontrol_jax import metrics as metrics_module
    from gencontrol_jax import simulation

    for module in (metrics_module, simulation):
        monkeypatch.setattr(module, "held", lambda value, tau: value)


def _same_bits(a, b) -> None:
    leaves_a, leaves_b = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(leaves_a) == len(leaves_b) > 10
    for x, y in zip(leaves_a, leaves_b):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)


def test_held_changes_no_bit_of_a_swarms_evaluation(monkeypatch, paper, nominal):
    """The swarm program with the kept metric carries through ``held`` and with the
    carries kept as they are (``held`` the identity): the same J, metrics and terms of
    every particle on every member of the paper batch, bit for bit (no particle
    diverges here: the frozen state is the next test's)."""
    import equinox as eqx

    from gencontrol_jax.tuning import ParameterSpace, Problem, swarm_cost

    problem = Problem.build(
        *gc.uncertainty_batch(paper.plant, paper.scenario, {"capacitance": 0.3})
    )
    for name in ("smc", "adaptive_smc"):
        template = gc.get_template(name).default(nominal)
        space = ParameterSpace.of(template)
        z = jax.random.uniform(jax.random.key(1), (12, space.dim))
        z = z.at[0].set(1.0).at[1].set(0.0)  # the cube's corners: the extreme gains
        out = {}
        for variant in ("held", "as they are"):
            if variant == "as they are":
                _without_held(monkeypatch)
            # (a fresh function: traced anew, with this variant's held)
            f = eqx.filter_jit(lambda z, sp, c, pr: swarm_cost(z, sp, c, pr, None, details=True))
            out[variant] = f(z, space, template, problem)
            monkeypatch.undo()
        _same_bits(out["held"], out["as they are"])


def test_held_changes_no_bit_of_a_frozen_diverged_run(monkeypatch):
    """A state that turns NaN: the run freezes its last finite state (the kept carry of
    the simulator's step) and its metrics, the same bits with ``held`` and without."""
    from gencontrol_jax.simulation import rollout

    plant, sc, ctrl = diverging_loop()
    out = {}
    for variant in ("held", "as they are"):
        if variant == "as they are":
            _without_held(monkeypatch)
        out[variant] = jax.jit(lambda p, c, s: rollout(p, c, s, record=True))(plant, ctrl, sc)
        monkeypatch.undo()
    assert bool(out["held"].metrics.diverged)
    assert np.all(np.isfinite(np.asarray(out["held"].final_state)))
    _same_bits(out["held"], out["as they are"])
