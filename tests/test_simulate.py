"""Simulator options: one-period computation delay, ZOH saturation, batched calls."""

import sys

import equinox as eqx
import numpy as np
import pytest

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


def test_the_initial_carry_is_batched_with_its_inputs_and_keeps_its_values():
    """``batched_like`` leaves every value as it is (NaN, integers, booleans; PRNG keys
    untouched) but makes it batched under ``vmap`` when an input is (a carry that is not
    cannot leave a ``vmap`` with ``out_axes=None``; one that is batched must)."""
    import jax
    import jax.numpy as jnp
    import pytest

    from gencontrol_jax.simulation import batched_like

    carry = (
        jnp.array([1.0, jnp.nan, -0.0]),
        jnp.arange(3),
        jnp.array(True),
        jax.random.key(0),
    )
    gains = jnp.array([0.5, jnp.nan, 2.0])
    out = jax.vmap(lambda g: batched_like(carry, (g,)))(gains)
    for a, b in zip(out[:3], carry[:3]):
        assert a.shape == (3, *b.shape) and a.dtype == b.dtype
        assert all(np.array_equal(np.asarray(x), np.asarray(b), equal_nan=True) for x in a)
    key = np.asarray(jax.random.key_data(carry[3]))
    assert all(np.array_equal(k, key) for k in np.asarray(jax.random.key_data(out[3])))
    jax.vmap(lambda g: carry[:3], out_axes=None)(gains)  # unbatched without it
    with pytest.raises(ValueError):
        jax.vmap(lambda g: batched_like(carry[:3], (g,)), out_axes=None)(gains)


@pytest.mark.parametrize("details", [False, True], ids=["J", "as-the-tuner"])
def test_a_swarm_batches_the_simulation_loop_body_once_per_vmap_level(nominal, details):
    """vmap of the scan re-batches its body until the carry's batching is stable; with
    the initial carry batched (``batched_like``) the swarm program (particles inside
    batch members) batches it once per level plus its nested loops, not 11 times; J
    alone and as the tuner scores a swarm (with every particle's metrics)."""
    import jax
    import jax.numpy as jnp
    from jax._src.interpreters import batching
    from jax._src.lax.control_flow import loops

    from gencontrol_jax.tuning.pso import _swarm_cost
    from gencontrol_jax.tuning.space import ParameterSpace

    case = gc.paper_case(t_end=0.02)
    problem = gc.Problem.build(
        *gc.uncertainty_batch(case.plant, case.scenario, {"inductance": 0.3}), case.objective
    )
    ctrl = gc.get_template("adaptive_smc").default(nominal)
    space = ParameterSpace.of(ctrl)
    calls = []
    original = loops.batching.batch_jaxpr

    def counted(*args, **kwargs):
        # the scan's re-batching (its conditionals' branches are batched once each)
        calls.append(sys._getframe(1).f_code.co_name)
        return original(*args, **kwargs)

    loops.batching.batch_jaxpr = counted
    try:
        jax.make_jaxpr(lambda z: _swarm_cost(z, space, ctrl, problem, details))(
            jnp.zeros((4, space.dim))
        )
    finally:
        loops.batching.batch_jaxpr = original
    assert batching.batch_jaxpr is original
    scans = [c for c in calls if c == "_scan_batching_rule"]
    assert 0 < len(scans) <= 4, calls
    # the rest are the conditionals' branches (the metrics' two conditionals, two
    # branches each, batched once per vmap level): 8 today, not once per period
    assert len(calls) - len(scans) <= 8, calls


SCRIPTED_DT = 1e-3


def _scripted_run(nan_after: float):
    """0.1 s of the scripted plant (its time state advances one period per step, its
    second state turns NaN once a Runge-Kutta stage reaches ``nan_after``), recorded."""
    import jax.numpy as jnp
    from _toy_plants import ConstantInput, ScriptedPlant

    from gencontrol_jax.controllers import gain

    t = np.linspace(0.0, 1.0, 11)
    plant = ScriptedPlant(
        times=jnp.asarray(t), values=jnp.asarray(100.0 + 0 * t), nan_after=nan_after
    )
    sc = gc.Scenario.build(
        t_end=0.1,
        control_period=SCRIPTED_DT,
        reference=100.0,
        exogenous={"load": 0.0},
        initial_state=[0.0, 0.0],
    )
    return plant, gc.simulate(plant, ConstantInput(u=gain(0.0)), sc, record=True)


def test_a_step_that_turns_the_state_non_finite_freezes_the_state_it_started_from():
    """Period k's step is finished and checked at the start of period k + 1 (the packed
    carry): the recorded flag of period k is that step's, the state freezes at the one
    the failing step started from, and the final state is that frozen state."""
    import jax.numpy as jnp

    from gencontrol_jax.integrators import RK4
    from gencontrol_jax.simulation import advance

    plant, res = _scripted_run(nan_after=0.05)
    dt = SCRIPTED_DT
    ok = np.asarray(res.trajectory["next_state_finite"])
    state = np.asarray(res.trajectory["state"])
    bad = int(np.argmin(ok))
    assert 0 < bad < len(ok) - 1
    assert ok[:bad].all() and not ok[bad:].any()
    w = {"load": jnp.asarray(0.0)}

    def step(x):
        return np.asarray(advance(plant, RK4(), jnp.asarray(x), jnp.asarray(0.0), w, dt))

    # the flag belongs to the step out of that period's state, not to the state itself
    assert np.isfinite(step(state[bad - 1])).all() and not np.isfinite(step(state[bad])).all()
    np.testing.assert_array_equal(state[bad:], np.broadcast_to(state[bad], state[bad:].shape))
    np.testing.assert_array_equal(state[bad], step(state[bad - 1]))
    np.testing.assert_array_equal(np.asarray(res.final_state), state[bad])
    assert np.isfinite(state).all() and bool(res.metrics.diverged)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_packing_the_state_in_complex_pairs_changes_no_bit(n, dtype):
    import jax
    import jax.numpy as jnp

    from gencontrol_jax.simulation import _pack, _unpack

    with jax.enable_x64(dtype == np.float64):
        values = np.array([np.pi, -0.0, np.inf, -np.inf, np.nan, 1e-30, -7.25], dtype)
        parts = [jnp.asarray(values * (i + 1)) for i in range(n)]
        packed = _pack(parts)
        assert len(packed) == (n + 1) // 2
        back = jax.jit(lambda p: _unpack(p))(packed)
        view = np.uint32 if dtype == np.float32 else np.uint64
        for a, b in zip(parts, back):
            assert b.dtype == a.dtype
            np.testing.assert_array_equal(np.asarray(b).view(view), np.asarray(a).view(view))


def test_only_the_last_step_failing_is_caught_after_the_loop():
    """The last period's step is checked after the scan (no later period checks it)."""
    # stages of the last step (from t = 0.099) reach 0.0995: only that step turns NaN
    _, res = _scripted_run(nan_after=0.09925)
    ok = np.asarray(res.trajectory["next_state_finite"])
    assert ok[:-1].all() and not ok[-1]
    assert bool(res.metrics.diverged)
    np.testing.assert_array_equal(np.asarray(res.final_state), res.trajectory["state"][-1])


def test_the_first_period_sees_the_initial_state_as_given():
    """The step of period k is finished (projection, latch of the held input) at the start
    of period k + 1; period 0 has no step behind it and sees the initial state unchanged,
    also where the latch would rewrite it (a proper transfer function keeps its held input
    in the state)."""
    import jax.numpy as jnp
    from _toy_plants import ConstantInput

    from gencontrol_jax.controllers import gain
    from gencontrol_jax.plants import TransferFunctionPlant
    from gencontrol_jax.scenario import step_scenario

    plant = TransferFunctionPlant(num=[1.0, 2.0], den=[1.0, 1.0])
    assert plant.feedthrough
    sc = step_scenario(plant, t_end=0.05, control_period=0.01)
    x0 = jnp.asarray([0.3, 0.7], jnp.result_type(float))
    sc = eqx.tree_at(lambda s: s.initial_state, sc, x0, is_leaf=lambda v: v is None)
    res = gc.simulate(plant, ConstantInput(u=gain(0.25)), sc, record=True)
    state = np.asarray(res.trajectory["state"])
    np.testing.assert_array_equal(state[0], np.asarray(x0))  # not latched to the rest input
    assert state[1][-1] == np.float32(0.25)  # period 0's held input, latched after its step


def test_a_one_member_problem_is_simulated_without_a_vmap_to_the_same_bits(nominal):
    """A one-member problem (the nominal case, a reference solve) is simulated as the
    member itself, the member axis added after: no loop of the simulation is batched
    (a diffrax solve's while loops and the scan are traced once; the batching pass is
    counted) and every output equals the ``vmap`` of one it replaced, to the bit: J,
    metrics and trajectories, with a sensor chain's per-member noise key (a member's
    own index too) and with the reference solver."""
    import jax
    import jax.numpy as jnp
    from jax._src.lax.control_flow import loops

    from gencontrol_jax.implementation import Implementation, Sensor
    from gencontrol_jax.integrators import Diffrax

    case = gc.paper_case(t_end=0.02)
    plain = gc.Problem.build(case.plant, case.scenario, case.objective)
    sensor = Sensor(noise_rms=jnp.asarray(0.05), filter_tau=jnp.asarray(2e-4))
    impl = Implementation.build(case.plant, {"v_out": sensor})
    ctrl = gc.get_template("adaptive_smc").default(nominal)

    def vmap_of_one(problem, record):
        member = problem.member_fn(ctrl, record)
        return jax.vmap(member)(problem.plants, problem.scenarios, problem._ids())

    calls = []
    original = loops.batching.batch_jaxpr

    def counted(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    for problem in (
        plain,
        plain.replace(implementation=impl),
        # a member that was another batch's fifth: its own noise key
        plain.replace(implementation=impl, member_ids=np.asarray([5])),
        plain.replace(integrator=Diffrax(rtol=1e-6, atol=1e-6)),
    ):
        assert problem.batch_size == 1
        for record in (False, True):
            loops.batching.batch_jaxpr = counted
            try:
                jax.make_jaxpr(lambda c, p=problem, r=record: p.costs(c, r))(ctrl)
            finally:
                loops.batching.batch_jaxpr = original
            assert calls == [], problem.integrator
            got = jax.jit(lambda c, p=problem, r=record: p.costs(c, r))(ctrl)
            want = jax.jit(lambda p=problem, r=record: vmap_of_one(p, r))()
            assert jax.tree.structure(got) == jax.tree.structure(want)
            for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
                assert a.shape == b.shape and a.dtype == b.dtype
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            assert np.asarray(got[0]).shape == (1,)
