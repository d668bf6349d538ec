"""PSO engine, parameter space, reproducibility, sharding, compile-once, polish."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.controllers import Bound
from gencontrol_jax.tuning import ParameterSpace, Problem, evaluate, tune
from gencontrol_jax.tuning import pso as pso_mod

OPTIMUM = jnp.array([0.3, 0.7, 0.55])


def shifted_rastrigin(pop, args):
    z = (pop - OPTIMUM) * 4.0
    return jnp.sum(z**2 + 0.5 * (1 - jnp.cos(2 * jnp.pi * z)), axis=-1)


def test_pso_finds_known_minimum():
    res = pso_mod.minimize(
        shifted_rastrigin,
        None,
        jnp.full(3, 0.9),
        key=jax.random.key(1),
        population=64,
        generations=80,
    )
    np.testing.assert_allclose(res.best, np.asarray(OPTIMUM), atol=1e-2)
    assert res.cost < 1e-3
    assert np.all(np.diff(res.best_history) <= 0)  # all-time best never gets worse
    assert res.details is None  # (a plain fitness: no details to keep)
    assert np.all(res.best_history <= res.generation_history + 1e-12)


def test_pso_respects_the_unit_cube():
    # minimum outside the cube: the best must sit on the boundary, never beyond
    res = pso_mod.minimize(
        lambda p, a: jnp.sum((p - 1.5) ** 2, axis=-1),
        None,
        jnp.zeros(2),
        key=jax.random.key(0),
        population=16,
        generations=30,
    )
    assert np.all(res.best <= 1.0) and np.all(res.best >= 0.0)
    np.testing.assert_allclose(res.best, 1.0, atol=1e-6)


def test_parameter_space_maps_linear_and_log(nominal):
    ctrl = gc.get_template("adaptive_smc").default(nominal)
    space = ParameterSpace.of(ctrl)
    assert space.names == tuple(ctrl.bounds())
    lo = space.decode(jnp.zeros(space.dim), ctrl)
    hi = space.decode(jnp.ones(space.dim), ctrl)
    mid = space.decode(jnp.full(space.dim, 0.5), ctrl)
    for name, b in ctrl.bounds().items():
        assert float(getattr(lo, name)) == pytest.approx(b.low, rel=1e-5)
        assert float(getattr(hi, name)) == pytest.approx(b.high, rel=1e-5)
        want = np.sqrt(b.low * b.high) if b.log else 0.5 * (b.low + b.high)
        assert float(getattr(mid, name)) == pytest.approx(want, rel=1e-4)
    back = space.decode(space.encode(ctrl), ctrl)
    for name in space.names:
        assert float(getattr(back, name)) == pytest.approx(float(getattr(ctrl, name)), rel=1e-5)


def test_bad_bounds_and_gains_name_the_field(nominal):
    cls = gc.get_template("smc_boundary_layer")
    good = cls.default(nominal)
    with pytest.raises(ValueError, match=r"'phi' = 50.*outside its bounds"):
        cls(kv=good.kv, K=good.K, phi=gc.controllers.gain(50.0))

    class BadBounds(cls):  # a subclass only to break bounds(): exercises the check
        def bounds(self):
            return {**super().bounds(), "K": Bound(0.5, 1e-3, log=True)}

    with pytest.raises(ValueError, match="'K' has low > high"):
        BadBounds(kv=good.kv, K=good.K, phi=good.phi)


@pytest.fixture(scope="module")
def nominal_problem(paper):
    return Problem.build(*paper)


def test_tune_is_reproducible_and_sharding_matches_one_device(nominal_problem, nominal):
    ctrl = gc.get_template("smc_boundary_layer").default(nominal)
    kw = dict(population=16, generations=6, chunk=3)
    a = tune(nominal_problem, ctrl, key=jax.random.key(3), **kw)
    b = tune(nominal_problem, ctrl, key=jax.random.key(3), **kw)
    one = tune(nominal_problem, ctrl, key=jax.random.key(3), devices=jax.devices()[:1], **kw)
    assert a.devices == len(jax.local_devices())
    assert one.devices == 1
    np.testing.assert_array_equal(a.unit_point, b.unit_point)
    np.testing.assert_array_equal(a.best_history, b.best_history)
    np.testing.assert_allclose(a.best_history, one.best_history, rtol=1e-6)
    np.testing.assert_allclose(a.unit_point, one.unit_point, rtol=1e-6)
    c = tune(nominal_problem, ctrl, key=jax.random.key(4), **kw)
    assert not np.array_equal(a.unit_point, c.unit_point)
    # the tuned gains are inside the bounds and the result is what evaluate() reports
    for name, b_ in ctrl.bounds().items():
        assert b_.low <= float(getattr(a.controller, name)) <= b_.high
    assert evaluate(nominal_problem, a.controller).cost == pytest.approx(a.cost, rel=1e-5)


def test_a_seed_gives_the_same_swarm_on_any_device_count(nominal_problem, nominal):
    """An odd population on every local device and on one: the same particles, the same
    J history (the sharded evaluation pads the swarm, the optimiser never sees it)."""
    ctrl = gc.get_template("cascaded_pi").default(nominal)
    kw = dict(population=5, generations=3, chunk=3)
    a = tune(nominal_problem, ctrl, key=jax.random.key(7), **kw)
    one = tune(nominal_problem, ctrl, key=jax.random.key(7), devices=jax.devices()[:1], **kw)
    assert a.population == one.population == 5
    np.testing.assert_allclose(a.best_history, one.best_history, rtol=1e-6)
    np.testing.assert_allclose(a.unit_point, one.unit_point, rtol=1e-6)


_EIGHT_DEVICES = """
import json, sys
import jax
import gencontrol_jax as gc
from gencontrol_jax.tuning import Problem, tune
assert gc.use_host_devices(8) == 8
problem = Problem.build(*gc.paper_case())
ctrl = gc.get_template("cascaded_pi").default(gc.paper_case().nominal_values())
res = tune(problem, ctrl, key=jax.random.key(7), population=5, generations=3, chunk=3)
print(json.dumps({"devices": res.devices, "n": len(jax.devices()),
                  "point": [float(v) for v in res.unit_point],
                  "history": [float(v) for v in res.best_history]}))
"""


def test_eight_devices_give_the_same_swarm_and_import_sets_no_devices(nominal_problem, nominal):
    """In a fresh process: ``import gencontrol_jax`` starts nothing and sets no flag;
    ``gc.use_host_devices(8)`` gives 8 CPU devices and the same tuned point as one device
    here; a second count once JAX has started is refused with an explanation."""
    import json
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env.pop("GENCONTROL_HOST_DEVICES", None)
    probe = (
        "import os, gencontrol_jax\n"
        "from jax._src import xla_bridge\n"
        "assert not xla_bridge.backends_are_initialized()\n"
        "assert 'XLA_FLAGS' not in os.environ and 'JAX_NUM_CPU_DEVICES' not in os.environ\n"
        "import jax; jax.numpy.zeros(1)\n"
        "try:\n    gencontrol_jax.use_host_devices(len(jax.devices()) + 1)\n"
        "except RuntimeError as e:\n    print('refused:', e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "refused:" in out.stdout and "before the process's first JAX" in out.stdout
    run = subprocess.run(
        [sys.executable, "-c", _EIGHT_DEVICES],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    eight = json.loads(run.stdout.strip().splitlines()[-1])
    assert eight["devices"] == 8 and eight["n"] == 8
    ctrl = gc.get_template("cascaded_pi").default(nominal)
    one = tune(
        nominal_problem,
        ctrl,
        key=jax.random.key(7),
        population=5,
        generations=3,
        chunk=3,
        devices=jax.devices()[:1],
    )
    np.testing.assert_allclose(eight["history"], one.best_history, rtol=1e-6)
    np.testing.assert_allclose(eight["point"], one.unit_point, rtol=1e-6)


def test_a_swarm_scores_every_particle_on_every_member_as_alone(nominal):
    """The swarm program runs members x particles as one flat lane axis: each (member,
    particle) lane must be that particle's gains on that member's plant, as a lone
    evaluation scores it (distinct members and particles, so a mixed-up lane order
    fails)."""
    case = gc.paper_case(t_end=0.03)
    problem = Problem.build(
        *gc.uncertainty_batch(case.plant, case.scenario, {"inductance": 0.3, "input_voltage": 0.2}),
        case.objective,
    )
    ctrl = gc.get_template("smc_boundary_layer").default(nominal)
    space = ParameterSpace.of(ctrl)
    z = jax.random.uniform(jax.random.key(3), (5, space.dim))
    swarm = jax.vmap(lambda u: space.decode(u, ctrl))(z)
    j = np.asarray(problem.member_swarm_costs(swarm))
    assert j.shape == (problem.batch_size, 5)
    alone = np.stack(
        [np.asarray(problem.costs(space.decode(z[p], ctrl))[0]) for p in range(5)], axis=1
    )
    np.testing.assert_allclose(j, alone, rtol=1e-5)


def test_swarm_cost_compiles_once_per_structure(nominal_problem, nominal):
    ctrl = gc.get_template("super_twisting").default(nominal)
    tune(nominal_problem, ctrl, key=jax.random.key(0), population=8, generations=4, chunk=2)
    traces = pso_mod.TRACE_COUNTS["swarm_cost"]
    # more generations, more chunks, other gains, other key: no new trace
    other = gc.get_template("super_twisting").default(nominal)
    tune(nominal_problem, other, key=jax.random.key(1), population=8, generations=10, chunk=2)
    assert pso_mod.TRACE_COUNTS["swarm_cost"] == traces


def test_progress_is_reported_every_chunk_generations_and_at_the_last(nominal):
    """6 generations reported every generation and every 4: at generations 1..6 and at
    4 and 6, each report the best J up to that generation (the all-time best at the
    last); the interval changes no result."""
    case = gc.paper_case(t_end=0.03)
    problem = Problem.build(
        *gc.uncertainty_batch(case.plant, case.scenario, {"inductance": 0.3}), case.objective
    )
    ctrl = gc.get_template("smc_boundary_layer").default(nominal)
    runs, calls = {}, {}
    for chunk in (1, 4):
        calls[chunk] = []
        runs[chunk] = tune(
            problem,
            ctrl,
            key=jax.random.key(3),
            population=8,
            generations=6,
            chunk=chunk,
            progress=lambda g, j, c=chunk: calls[c].append((g, j)),
        )
    ref = runs[1]
    assert runs[4].cost == ref.cost and ref.best_history.shape == (6,)
    np.testing.assert_array_equal(runs[4].best_history, ref.best_history)
    assert calls[1] == [(g, float(ref.best_history[g - 1])) for g in range(1, 7)]
    assert calls[4] == [(4, float(ref.best_history[3])), (6, ref.cost)]


def test_a_run_traces_its_programs_once_and_a_second_swarm_of_any_length_none(nominal):
    """A run traces its scoring program and each of the optimiser's three programs
    once (the state ``_init`` returns keys ``_ask`` as ``_tell``'s does); the design
    loop's second swarm of a near miss (twice the generations) runs them, as a shorter
    run does (only the small set-up program is compiled for another step count), and
    another structure of the same dimension traces its scoring program only. (A
    problem and a population of their own: no other test has traced these programs.)"""
    nominal_problem = Problem.build(*gc.paper_case(t_end=0.02))
    ctrl = gc.get_template("smc_boundary_layer").default(nominal)
    before = dict(pso_mod.TRACE_COUNTS)
    first = tune(nominal_problem, ctrl, key=jax.random.key(0), population=6, generations=9)
    traces = dict(pso_mod.TRACE_COUNTS)
    assert traces["score"] == before["score"] + 1
    assert traces["optimiser"] == before["optimiser"] + 3
    second = tune(
        nominal_problem,
        ctrl,
        key=jax.random.key(1),
        population=6,
        generations=18,
        seeds=(first.controller,),
    )
    assert second.best_history.shape == (18,)
    assert second.cost <= first.cost * (1 + 1e-6)  # (its seed: the first one's best)
    third = tune(nominal_problem, ctrl, key=jax.random.key(2), population=6, generations=2)
    assert third.best_history.shape == (2,)
    assert pso_mod.TRACE_COUNTS == traces
    # another structure of three gains: its scoring program only
    other = gc.get_template("super_twisting").default(nominal)
    assert ParameterSpace.of(other).dim == ParameterSpace.of(ctrl).dim
    tune(nominal_problem, other, key=jax.random.key(0), population=6, generations=2)
    assert pso_mod.TRACE_COUNTS["score"] == traces["score"] + 1
    assert pso_mod.TRACE_COUNTS["optimiser"] == traces["optimiser"]


def test_independent_swarms_are_the_one_swarm_runs_side_by_side(nominal):
    """``swarms=3`` runs three swarms in the same programs, every generation scoring
    their 24 particles in one call: swarm 0 is the one-swarm run with the key itself, swarm i
    the one with ``swarm_keys``' key i, here reported every 4 generations against single runs
    reported at the end, every swarm seeded with the template and one more controller; the
    result is the best swarm's, its histories the best of any swarm so far; another key
    traces nothing new. No restart's key is ``fold_in(key, 1)``, the design loop's key
    for a near miss's second swarm."""
    case = gc.paper_case(t_end=0.03)
    problem = Problem.build(
        *gc.uncertainty_batch(case.plant, case.scenario, {"inductance": 0.3}), case.objective
    )
    ctrl = gc.get_template("smc_boundary_layer").default(nominal)
    space = ParameterSpace.of(ctrl)
    seeded = space.decode(jnp.full(space.dim, 0.3), ctrl)
    kw = dict(population=8, generations=6, seeds=(seeded,))
    calls = []
    key = jax.random.key(3)
    res = tune(
        problem, ctrl, key=key, swarms=3, chunk=4, progress=lambda g, j: calls.append((g, j)), **kw
    )
    keys = pso_mod.swarm_keys(key, 3)
    alone = [tune(problem, ctrl, key=k, chunk=7, **kw) for k in (key, keys[1], keys[2])]
    data = [tuple(np.asarray(jax.random.key_data(k)).ravel()) for k in keys]
    assert len(set(data)) == 3 and data[0] == tuple(np.asarray(jax.random.key_data(key)))
    assert tuple(np.asarray(jax.random.key_data(jax.random.fold_in(key, 1)))) not in data
    assert res.swarms == 3 and res.evaluations == 3 * 8 * 7
    np.testing.assert_allclose(res.swarm_costs, [r.cost for r in alone], rtol=1e-6)
    assert len(set(res.swarm_costs)) == 3  # (three different swarms)
    winner = int(np.argmin(res.swarm_costs))
    assert res.cost == min(res.swarm_costs)
    np.testing.assert_allclose(res.unit_point, alone[winner].unit_point, rtol=1e-6)
    best = np.min([r.best_history for r in alone], axis=0)
    np.testing.assert_allclose(res.best_history, best, rtol=1e-6)
    gen = np.min([r.generation_history for r in alone], axis=0)
    np.testing.assert_allclose(res.generation_history, gen, rtol=1e-6)
    assert [g for g, _ in calls] == [4, 6] and calls[-1][1] == res.cost
    assert calls[0][1] == res.best_history[3]
    # the gains are the winner's, decoded as for one swarm
    assert res.gains == alone[winner].gains
    traces = pso_mod.TRACE_COUNTS["swarm_cost"]
    tune(problem, ctrl, key=jax.random.key(4), swarms=3, chunk=4, **kw)
    assert pso_mod.TRACE_COUNTS["swarm_cost"] == traces
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="swarms must be an integer >= 1"):
            tune(problem, ctrl, key=key, swarms=bad, **kw)


def test_an_attempt_tunes_with_the_runs_swarms(nominal):
    """A design's ``swarms`` reaches the candidate's tune: the attempt's evaluations
    count every swarm, its ``tuned`` event lists each one's J and keeps the best."""
    from gencontrol_jax.progress import describe
    from gencontrol_jax.search import DesignSettings
    from gencontrol_jax.search.attempt import AttemptJob, run_attempt

    case = gc.paper_case(t_end=0.03)
    problems = {"nominal": Problem.build(case.plant, case.scenario, case.objective), "batch": None}
    source = gc.template_source("smc_boundary_layer")
    seen = []
    job = AttemptJob(source=source, aid=0, seed=0, population=4, generations=2, swarms=2)
    job = dataclasses.replace(job, retune_near_miss=False)
    out = run_attempt(job, problems, nominal, lambda kind, **e: seen.append((kind, e)))
    assert out["ok"], out
    tuned = next(e for kind, e in seen if kind == "tuned")
    assert len(tuned["swarm_costs"]) == 2 and tuned["cost"] == min(tuned["swarm_costs"])
    assert out["summary"]["evaluations"] == 2 * 4 * 3
    line = describe({"type": "tuned", **tuned})  # what the command prints
    assert f"best of 2 swarms: {tuned['swarm_costs'][0]:.4f} / " in line
    with pytest.raises(ValueError, match="swarms must be >= 1"):
        DesignSettings(swarms=0)
    for bad in (True, 2.0):
        with pytest.raises(ValueError, match="swarms must be an integer"):
            DesignSettings(swarms=bad)


def test_new_weights_and_limits_do_not_retrace(nominal_problem, nominal):
    """Weights and limit values are arrays in the pytree: a changed weight or limit
    reuses the compiled swarm cost (and changes J as it should)."""
    ctrl = gc.get_template("super_twisting").default(nominal)
    kw = dict(key=jax.random.key(0), population=8, generations=2, chunk=2)
    first = tune(nominal_problem, ctrl, **kw)
    traces = pso_mod.TRACE_COUNTS["swarm_cost"]
    obj = nominal_problem.objective
    heavier = gc.Objective(
        spec=gc.Spec(overshoot=0.03, steady_state_error=0.01, peak_deviation=0.04),
        weights=gc.Weights(itae=5.0, chattering=0.1, penalty=20.0),
        aggregate=obj.aggregate,
    )
    second = tune(nominal_problem.replace(objective=heavier), ctrl, **kw)
    assert pso_mod.TRACE_COUNTS["swarm_cost"] == traces
    assert second.cost != pytest.approx(first.cost, rel=1e-3)
    # a new limit *structure* (another quantity limited) is a new program
    structured = gc.Objective(spec=gc.Spec(undershoot=0.02))
    tune(nominal_problem.replace(objective=structured), ctrl, **kw)
    assert pso_mod.TRACE_COUNTS["swarm_cost"] > traces


def test_the_tuned_controller_is_the_one_scored_and_the_swarm_evaluates_it(nominal):
    """``tune``'s controller has the gains the swarm simulated its best particle with
    (as its program decoded them), and ``res.evaluation`` comes from those simulations:
    its J is exactly the optimiser's best, and :func:`evaluate` of the controller (a
    program of its own, one lane per member) reports the same per-member J to the bit,
    and the same metrics, terms and verdict. (An eager decode of the unit point rounds
    some gains differently in their last bit: with three swarms here, J of those gains
    differs from the optimiser's in its last bits.) One swarm and three, on a
    batch. (Per-member J to the bit between the
    two programs holds on this CPU, one lane per member in each; elsewhere to 1e-6.)"""
    case = gc.paper_case(t_end=0.03)
    problem = Problem.build(
        *gc.uncertainty_batch(case.plant, case.scenario, {"inductance": 0.3}), case.objective
    )
    ctrl = gc.get_template("adaptive_smc").default(nominal)
    space = ParameterSpace.of(ctrl)
    for swarms in (1, 3):
        res = tune(
            problem,
            ctrl,
            key=jax.random.key(5),
            population=8,
            generations=6,
            chunk=4,
            swarms=swarms,
        )
        ev = res.evaluation
        assert ev is not None and ev.cost == res.cost
        assert ev.member_costs.shape == (problem.batch_size,)
        assert float(problem.objective.combine(jnp.asarray(ev.member_costs))) == res.cost
        fresh = evaluate(problem, res.controller)
        if jax.default_backend() == "cpu":
            assert fresh.cost == res.cost
            np.testing.assert_array_equal(fresh.member_costs, ev.member_costs)
        np.testing.assert_allclose(fresh.member_costs, ev.member_costs, rtol=1e-6)
        for a, b in zip(jax.tree.leaves(fresh.metrics), jax.tree.leaves(ev.metrics)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-12)
        assert fresh.terms.keys() == ev.terms.keys()
        np.testing.assert_allclose(list(fresh.terms.values()), list(ev.terms.values()), rtol=1e-5)
        assert fresh.passed == ev.passed and fresh.nominal_passed == ev.nominal_passed
        assert [c["passed"] for c in fresh.spec.values()] == [c["passed"] for c in ev.spec.values()]
        # the gains: the unit point's, up to the decode's last bit; the described gains
        # are the controller's
        decoded = space.decode(jnp.asarray(res.unit_point), ctrl)
        for n in space.names:
            np.testing.assert_allclose(getattr(res.controller, n), getattr(decoded, n), rtol=1e-6)
            assert res.gains[n] == np.asarray(getattr(res.controller, n)).tolist()
        # rebuilt from its described gains, the controller is the same to the bit
        rebuilt = space.assign(ctrl, json.loads(json.dumps(res.gains)))
        for a, b in zip(jax.tree.leaves(rebuilt), jax.tree.leaves(res.controller)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
            assert np.asarray(a).dtype == np.asarray(b).dtype


def test_the_best_particles_details_follow_evosaxs_rule():
    """``_best_details`` on made-up steps: the first step's lowest always counts, a later
    step's only when strictly lower (a tie keeps the earlier one), NaN is inf, the
    first of equal particles wins; several swarms take the winner's; a best J or point
    that is not the optimiser's gives no details."""
    nan, inf = np.nan, np.inf
    fit = np.array(
        [[inf, inf, inf], [3.0, nan, 2.0], [2.0, 5.0, 2.0], [nan, 1.5, 1.5], [1.5, 9, 9]],
        np.float32,
    )
    pop = np.arange(5 * 3 * 2, dtype=np.float32).reshape(5, 3, 2)
    details = {"tag": np.arange(15).reshape(5, 3) * 10, "pair": pop * 2}
    gen = np.where(np.isnan(fit), inf, fit).min(axis=1)
    got = pso_mod._best_details(gen, (fit, pop, details), pop[3, 1], 1.5, None)
    assert got["tag"] == 3 * 30 + 10  # step 3 (1.5), particle 1; step 4's tie is later
    np.testing.assert_array_equal(got["pair"], pop[3, 1] * 2)
    assert not np.shares_memory(got["pair"], details["pair"])  # (a copy)
    assert pso_mod._best_details(gen, (fit, pop, details), pop[3, 2], 1.5, None) is None
    assert pso_mod._best_details(gen, (fit, pop, details), pop[3, 1], 2.0, None) is None
    # all-inf steps only: step 0, particle 0
    allinf = np.full((2, 3), inf, np.float32)
    got = pso_mod._best_details(
        allinf.min(axis=1), (allinf, pop[:2], details), pop[0, 0], inf, None
    )
    assert got["tag"] == 0
    # two swarms (step, swarm, particle): the winner's own history decides
    fit2 = np.stack([fit, fit[::-1]], axis=1)
    pop2 = np.stack([pop, pop + 100], axis=1)
    det2 = {"tag": np.stack([details["tag"], details["tag"] + 1000], axis=1)}
    gen2 = np.where(np.isnan(fit2), inf, fit2).min(axis=2)
    got = pso_mod._best_details(gen2, (fit2, pop2, det2), pop2[0, 1, 0], 1.5, 1)
    assert got["tag"] == 1000  # swarm 1: fit[::-1] has 1.5 at its step 0, particle 0


def test_a_float64_tune_keeps_its_swarms_evaluation(nominal):
    """In float64 the swarm's evaluation is kept too (its J check is not a float32 one)."""
    from gencontrol_jax.verdict import to_float64

    case = gc.paper_case(t_end=0.01)
    with jax.enable_x64(True):
        problem, ctrl = to_float64(
            (Problem.build(case.plant, case.scenario), gc.get_template("smc").default(nominal))
        )
        res = tune(problem, ctrl, key=jax.random.key(0), population=4, generations=2)
        assert res.evaluation is not None and res.evaluation.cost == res.cost
        assert np.asarray(res.controller.kv).dtype == np.float64


def test_polish_only_kept_when_it_helps(nominal_problem, nominal):
    ctrl = gc.get_template("cascaded_pi").default(nominal)
    res = tune(
        nominal_problem,
        ctrl,
        key=jax.random.key(0),
        population=8,
        generations=3,
        polish_steps=5,
        polish_lr=0.005,
    )
    p = res.polish
    assert p is not None and p.steps == 5 and len(p.history) == 5
    assert p.cost_after <= p.cost_before
    assert res.cost == pytest.approx(p.cost_after)
    assert (p.gain > 0) == p.accepted
    # the swarm's evaluation is of the swarm's best: gone when polish moved the gains
    assert (res.evaluation is None) == p.accepted
