"""Scenarios: validation, schedules, uncertainty batches evaluated in one vmap."""

import jax
import numpy as np
import pytest

import gencontrol_jax as gc


def build(**kw):
    args = dict(
        t_end=0.1,
        control_period=50e-6,
        reference=100.0,
        exogenous={"input_voltage": 50.0, "load_resistance": 50.0},
    )
    args.update(kw)
    return gc.Scenario.build(**args)


def test_schedule_lookup():
    sc = build(
        exogenous={
            "input_voltage": 50.0,
            "load_resistance": [(0.0, 50.0), (0.05, 100.0), (0.08, 25.0)],
        }
    )
    assert sc.segment_starts == (0, 1000, 1600)
    assert [float(sc.signals(k)[1]["load_resistance"]) for k in (0, 999, 1000, 1599, 1600)] == [
        50.0,
        50.0,
        100.0,
        100.0,
        25.0,
    ]


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        (dict(control_period=-1.0), "control_period"),
        (dict(t_end=1e-4), "t_end"),
        (dict(reference=[(0.01, 100.0)]), "must start at t = 0"),
        (
            dict(
                exogenous={
                    "input_voltage": 50.0,
                    "load_resistance": [(0.0, 50.0), (0.05, 60.0), (0.02, 70.0)],
                }
            ),
            "must increase",
        ),
        (
            dict(
                exogenous={
                    "input_voltage": 50.0,
                    "load_resistance": [(0.0, 50.0), (0.050001, 60.0)],
                }
            ),
            "not a multiple of the control period",
        ),
        (
            dict(exogenous={"input_voltage": 50.0, "load_resistance": [(0.0, 50.0), (0.2, 1.0)]}),
            "after the end",
        ),
    ],
)
def test_bad_scenarios_name_the_problem(kw, match):
    with pytest.raises(ValueError, match=match):
        build(**kw)


def test_scenario_must_fit_the_plant(paper):
    plant = paper.plant
    with pytest.raises(ValueError, match="needs exogenous schedules"):
        build(exogenous={"input_voltage": 50.0}).check(plant)
    with pytest.raises(ValueError, match="has no exogenous input"):
        build(exogenous={"input_voltage": 50.0, "load_resistance": 50.0, "torque": 1.0}).check(
            plant
        )


def test_uncertainty_corners_and_monte_carlo(paper, nominal):
    plant, sc, _ = paper
    rel = {"inductance": 0.3, "capacitance": 0.3, "input_voltage": 0.2}
    plants, scs = gc.uncertainty_batch(plant, sc, rel)
    assert plants.inductance.shape == (9,)
    np.testing.assert_allclose(plants.inductance[0], 1e-3)
    np.testing.assert_allclose(np.unique(np.asarray(plants.inductance[1:])), [0.7e-3, 1.3e-3])
    np.testing.assert_allclose(scs.exogenous["input_voltage"].values[:, 0][1:3], [40.0, 60.0])
    mc1 = gc.uncertainty_batch(plant, sc, rel, mode="monte_carlo", n_draws=5, key=jax.random.key(7))
    mc2 = gc.uncertainty_batch(plant, sc, rel, mode="monte_carlo", n_draws=5, key=jax.random.key(7))
    np.testing.assert_array_equal(mc1[0].capacitance, mc2[0].capacitance)
    assert mc1[0].capacitance.shape == (6,)
    with pytest.raises(ValueError, match="neither a parameter"):
        gc.uncertainty_batch(plant, sc, {"inductnce": 0.3})
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):
        gc.uncertainty_batch(plant, sc, {"inductance": 1.5})
    # the batch is simulated in one vmapped call, member by member identical to single runs
    ctrl = gc.get_template("cascaded_pi").default(nominal)
    batch = gc.simulate(plants, ctrl, scs)
    assert batch.metrics.overshoot.shape == (9, 3)
    single = gc.simulate(
        *jax.tree.map(lambda a: a[4], (plants, scs))[:1], ctrl, jax.tree.map(lambda a: a[4], scs)
    )
    np.testing.assert_allclose(batch.metrics.overshoot[4], single.metrics.overshoot, rtol=1e-5)
    # V_in 40 V members start charged to 40 V
    np.testing.assert_allclose(
        gc.simulate(plants, ctrl, scs, record=True).trajectory["output"][:, 0],
        np.asarray(scs.exogenous["input_voltage"].values[:, 0]),
        rtol=1e-6,
    )


def test_absolute_uncertainty_ranges(paper):
    """V_in 40-70 V around 50 V (not centred) and L +-30 %: corners at the range ends."""
    plant, sc, _ = paper
    plants, scs = gc.uncertainty_batch(plant, sc, {"inductance": 0.3, "input_voltage": (40, 70)})
    vin = np.asarray(scs.exogenous["input_voltage"].values[:, 0])
    np.testing.assert_allclose(vin, [50, 40, 70, 40, 70], rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(plants.inductance), [1e-3, 0.7e-3, 0.7e-3, 1.3e-3, 1.3e-3]
    )
    # a schedule is scaled as a whole: the load steps keep their ratio
    _, scs = gc.uncertainty_batch(plant, sc, {"load_resistance": (25.0, 100.0)})
    np.testing.assert_allclose(np.asarray(scs.exogenous["load_resistance"].values[1]), [25, 50, 25])
    mc = gc.uncertainty_batch(
        plant,
        sc,
        {"input_voltage": (40, 70)},
        mode="monte_carlo",
        n_draws=50,
        key=jax.random.key(1),
    )
    draws = np.asarray(mc[1].exogenous["input_voltage"].values[1:, 0])
    assert draws.min() >= 40 - 1e-4 and draws.max() <= 70 + 1e-4 and draws.std() > 5
    with pytest.raises(ValueError, match="low < high"):
        gc.uncertainty_batch(plant, sc, {"input_voltage": (60, 40)})
    with pytest.raises(ValueError, match="relative half-range"):
        gc.uncertainty_batch(plant, sc, {"input_voltage": "wide"})


def test_each_member_starts_at_its_own_steady_state(paper):
    """initial_state = "steady_state": each member starts where its own plant rests at the
    reference (i_L = P / V_in with the member's V_in), so off-nominal members start on
    their equilibrium, not on the nominal one."""
    plant = paper.plant
    sc = gc.Scenario.build(
        t_end=0.05,
        control_period=5e-5,
        reference=100.0,
        exogenous={"input_voltage": 50.0, "load_resistance": 50.0},
        initial_state="steady_state",
    )
    plants, scs = gc.uncertainty_batch(plant, sc, {"input_voltage": (40, 62.5)})
    x0 = np.asarray(scs.initial_state)
    # ideal boost: v = 100 V, i_L = v^2 / (R V_in)
    np.testing.assert_allclose(x0[:, 1], 100.0, rtol=1e-5)
    np.testing.assert_allclose(x0[:, 0], [4.0, 5.0, 3.2], rtol=1e-4)
    # a controller holding the ideal duty 1 - V_in / v stays put from there
    from gencontrol_jax.controllers import OpenLoop, gain

    for i, vin in enumerate((50.0, 40.0, 62.5)):
        member = jax.tree.map(lambda a, i=i: a[i], (plants, scs))
        res = gc.simulate(member[0], OpenLoop(duty=gain(1 - vin / 100)), member[1], record=True)
        np.testing.assert_allclose(res.trajectory["output"], 100.0, rtol=1e-4)
    with pytest.raises(ValueError, match="initial_state must be"):
        gc.Scenario.build(
            t_end=0.05,
            control_period=5e-5,
            reference=100.0,
            exogenous={"input_voltage": 50.0, "load_resistance": 50.0},
            initial_state="cold",
        )


def test_equilibrium_of_every_shipped_plant():
    """The generic steady-state solver against each plant's hand formula."""
    import glob

    from gencontrol_jax.config import load_config

    for path in sorted(glob.glob(str(gc.config.PAPER_CASE.parent / "*.toml"))):
        cfg = load_config(path)
        p, s = cfg.plant, cfg.scenario
        r0, w0 = s.signals(0)
        x, u = p.equilibrium(r0, w0, s.control_period)
        resid = np.asarray(p.averaged_derivative(x, u, w0, s.control_period))
        scale = np.maximum(np.abs(np.asarray(x)), 1.0) / s.control_period
        assert np.all(np.abs(resid) < 1e-4 * scale), (path, resid)
        assert float(p.output(x, w0)) == pytest.approx(float(r0), rel=1e-5), path
