"""Simulator options: one-period computation delay, ZOH saturation, batched calls."""

import equinox as eqx
import numpy as np

import gencontrol_jax as gc


def test_one_period_delay_applies_the_previous_command(paper, nominal):
    plant, scenario, _ = paper
    ctrl = gc.get_template("cascaded_pi").default(nominal)
    now = gc.simulate(plant, ctrl, scenario, record=True).trajectory
    late = gc.simulate(plant, ctrl, scenario, record=True, delay=True).trajectory
    u_cmd = np.clip(np.asarray(late["command"]), 0.0, 0.95)
    u = np.asarray(late["input"])
    assert u[0] == 0.0  # nothing computed yet: the lower bound is held
    np.testing.assert_allclose(u[1:], u_cmd[:-1], rtol=1e-6)
    np.testing.assert_allclose(
        np.asarray(now["input"]), np.clip(np.asarray(now["command"]), 0.0, 0.95), rtol=1e-6
    )
    assert not np.allclose(np.asarray(now["output"]), np.asarray(late["output"]))


def test_commands_are_saturated_and_counted(paper, nominal):
    plant, scenario, _ = paper
    res = gc.simulate(plant, gc.get_template("smc").default(nominal), scenario, record=True)
    u, cmd = np.asarray(res.trajectory["input"]), np.asarray(res.trajectory["command"])
    assert u.min() >= 0.0 and u.max() <= 0.95
    outside = np.sum((cmd < 0.0) | (cmd > 0.95)) * scenario.control_period
    assert float(res.metrics.saturation_time) == np.float32(outside)


def test_the_simulate_function_does_not_shadow_its_module():
    """``gc.simulate`` is the function; the module is ``gencontrol_jax.simulation``."""
    import importlib
    import types

    module = importlib.import_module("gencontrol_jax.simulation")
    assert isinstance(module, types.ModuleType) and callable(gc.simulate)
    assert gc.simulate is module.simulate and gc.simulation is module


def test_batched_simulate_compiles_once_for_the_same_shapes(nominal):
    """A second batched call with other gains (same structure and batch shape) reuses the
    compiled program, like the unbatched path; a new structure traces once more."""
    from gencontrol_jax import simulation

    short = gc.paper_case(t_end=0.01)
    plants, scenarios = gc.uncertainty_batch(short.plant, short.scenario, {"inductance": 0.3})
    ctrl = gc.get_template("cascaded_pi").default(nominal)
    first = gc.simulate(plants, ctrl, scenarios)
    traces = dict(simulation.TRACE_COUNTS)
    other = eqx.tree_at(lambda c: c.kpv, ctrl, ctrl.kpv * 2.0)
    second = gc.simulate(plants, other, scenarios)
    assert simulation.TRACE_COUNTS == traces
    assert not np.array_equal(np.asarray(first.metrics.itae), np.asarray(second.metrics.itae))
    gc.simulate(plants, gc.get_template("smc").default(nominal), scenarios)
    assert simulation.TRACE_COUNTS["batch"] == traces["batch"] + 1
    gc.simulate(short.plant, ctrl, short.scenario)
    single = simulation.TRACE_COUNTS["single"]
    gc.simulate(short.plant, other, short.scenario)
    assert simulation.TRACE_COUNTS["single"] == single
