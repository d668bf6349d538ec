"""Verification at scale: seeded plant draws, chunked, sharded, and split over processes."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.montecarlo import DrawVerification
from gencontrol_jax.scenario import members_of
from gencontrol_jax.tuning import Problem, evaluate

RANGES = {"inductance": 0.3, "capacitance": 0.3, "input_voltage": (40, 60)}


@pytest.fixture(scope="module")
def case():
    plant, scenario, _ = gc.paper_case(t_end=0.05)
    ctrl = gc.get_template("adaptive_smc").default(gc.nominal_values(plant, scenario))
    return plant, scenario, ctrl


def test_draws_do_not_depend_on_the_chunking_and_each_is_its_own_plant(case):
    plant, scenario, ctrl = case
    problem = Problem.build(plant, scenario)
    a = gc.verify_draws(problem, ctrl, RANGES, draws=20, chunk=6, seed=3)
    b = gc.verify_draws(problem, ctrl, RANGES, draws=20, chunk=20, seed=3)
    np.testing.assert_array_equal(a.costs, b.costs)
    np.testing.assert_array_equal(a.passed, b.passed)
    assert a.draws == 20 and np.all(np.isfinite(a.costs))
    for n, (lo, hi) in {"inductance": (7e-4, 1.3e-3), "input_voltage": (40, 60)}.items():
        assert np.all((lo <= a.parameters[n]) & (a.parameters[n] <= hi))
    # another seed, other draws
    c = gc.verify_draws(problem, ctrl, RANGES, draws=20, chunk=20, seed=4)
    assert not np.allclose(c.parameters["inductance"], a.parameters["inductance"])
    # draw i re-built by hand and evaluated alone gives the same J and verdict
    nominal = {"inductance": 1e-3, "capacitance": 1100e-6, "input_voltage": 50.0}
    for i in (0, 7, 19):
        factors = {n: a.parameters[n][i] / v for n, v in nominal.items()}
        ((p, s),) = members_of(plant, scenario, [factors])
        ev = evaluate(Problem.build(p, s), ctrl)
        assert ev.cost == pytest.approx(a.costs[i], rel=1e-5)
        assert ev.passed == a.passed[i]
    # the worst-case table names the draw it came from
    for key, (v, i) in a.worst_case().items():
        assert v == a.values[key][i]
    assert a.worst(1)[0]["cost"] == a.costs.max()
    assert "20 monte_carlo draws" in a.report()


def test_a_grid_covers_the_corners(case):
    plant, scenario, ctrl = case
    g = gc.verify_draws(Problem.build(plant, scenario), ctrl, RANGES, draws=27, mode="grid")
    assert g.draws == 27
    assert sorted(set(np.round(g.parameters["input_voltage"], 9))) == [40.0, 50.0, 60.0]


def test_the_confidence_bound_is_clopper_pearson():
    def result(k, n):
        passed = np.arange(n) < k
        return DrawVerification({}, np.zeros(n), {}, {}, passed, "monte_carlo", 1, 1, 0.0)

    # all n pass: the one-sided 95 % bound is 0.05 ** (1 / n)
    assert result(40, 40).lower_bound() == pytest.approx(0.05 ** (1 / 40))
    assert result(0, 40).lower_bound() == 0.0
    r = result(95, 100)
    assert r.pass_fraction == 0.95 and 0.89 < r.lower_bound() < 0.95


def test_bad_arguments_name_the_problem(case):
    plant, scenario, ctrl = case
    problem = Problem.build(plant, scenario)
    with pytest.raises(ValueError, match="neither a parameter"):
        gc.verify_draws(problem, ctrl, {"inductence": 0.3}, draws=4)
    with pytest.raises(ValueError, match="mode"):
        gc.verify_draws(problem, ctrl, RANGES, draws=4, mode="sobol")
    batch = Problem.build(*gc.uncertainty_batch(plant, scenario, {"inductance": 0.3}))
    with pytest.raises(ValueError, match="one-member"):
        gc.verify_draws(batch, ctrl, RANGES, draws=4)


_PROCESS = """
import json, sys
import jax
jax.config.update("jax_cpu_collectives_implementation", "gloo")
jax.distributed.initialize(f"127.0.0.1:{sys.argv[1]}", num_processes=2, process_id=int(sys.argv[2]))
import gencontrol_jax as gc
from gencontrol_jax.tuning import Problem
plant, scenario, _ = gc.paper_case(t_end=0.05)
ctrl = gc.get_template("adaptive_smc").default(gc.nominal_values(plant, scenario))
r = gc.verify_draws(Problem.build(plant, scenario), ctrl,
                    {"inductance": 0.3, "capacitance": 0.3, "input_voltage": (40, 60)},
                    draws=24, chunk=4, seed=1)
print(json.dumps({"processes": r.processes, "costs": r.costs.tolist(),
                  "passed": r.passed.tolist(), "L": r.parameters["inductance"].tolist()}))
"""


def test_two_processes_give_the_single_process_result(case, tmp_path):
    """Two local JAX processes (jax.distributed, CPU collectives) split the chunks and
    gather the draws: each returns exactly what one process computes alone."""
    plant, scenario, ctrl = case
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    env["JAX_PLATFORMS"] = "cpu"
    script = tmp_path / "proc.py"
    script.write_text(_PROCESS)
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(port), str(i)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=Path(__file__).parent,
        )
        for i in (0, 1)
    ]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
        outs.append(json.loads(out.strip().splitlines()[-1]))
    single = gc.verify_draws(
        Problem.build(plant, scenario), ctrl, RANGES, draws=24, chunk=4, seed=1
    )
    for o in outs:
        assert o["processes"] == 2
        np.testing.assert_allclose(o["costs"], single.costs, rtol=1e-6)
        assert o["passed"] == single.passed.tolist()
        np.testing.assert_allclose(o["L"], single.parameters["inductance"], rtol=1e-12)


def test_draws_of_an_implemented_loop_have_their_own_noise(case):
    """With implementation effects the draws run as implemented, draw i with the noise
    key of member i whatever the chunking (not the ideal loop, not one shared draw)."""
    from gencontrol_jax.implementation import Implementation, Sensor

    plant, scenario, ctrl = case
    impl = Implementation.build(
        plant, {"v_out": Sensor(bits=12, full_scale=(0.0, 150.0), noise_rms=0.3)}, pwm_bits=10
    )
    implemented = Problem.build(plant, scenario, implementation=impl)
    ranges = {"inductance": 0.3}
    a = gc.verify_draws(implemented, ctrl, ranges, draws=8, chunk=2)
    b = gc.verify_draws(implemented, ctrl, ranges, draws=8, chunk=8)
    ideal = gc.verify_draws(Problem.build(plant, scenario), ctrl, ranges, draws=8, chunk=8)
    # an ADC or PWM makes J jump with the state: another chunk size (another XLA program)
    # may round one sample a level differently (about 1e-5 of J seen)
    np.testing.assert_allclose(a.costs, b.costs, rtol=1e-4)
    assert not np.allclose(a.costs, ideal.costs, rtol=1e-2)
    # draw 3 alone, as member 3 (its noise key) of a problem of its own plant: the same J
    ((p, s),) = members_of(plant, scenario, [{"inductance": a.parameters["inductance"][3] / 1e-3}])
    alone = Problem.build(p, s, implementation=impl).replace(member_ids=np.array([3]))
    assert evaluate(alone, ctrl).cost == pytest.approx(a.costs[3], rel=1e-3)  # see above


def test_the_array_built_batch_is_the_member_by_member_one(case):
    """scaled_batch builds a chunk with array operations; it is exactly what building
    each member and stacking them gives (every leaf, every shape)."""
    import jax

    from gencontrol_jax.scenario import scaled_batch, stack

    plant, scenario, _ = case
    factors = {"inductance": np.array([0.8, 1.1, 1.3]), "input_voltage": np.array([0.9, 1.0, 1.2])}
    fast = scaled_batch(plant, scenario, factors)
    rows = [{k: v[i] for k, v in factors.items()} for i in range(3)]
    pairs = members_of(plant, scenario, rows)
    slow = stack([p for p, _ in pairs]), stack([s for _, s in pairs])
    assert jax.tree.structure(fast) == jax.tree.structure(slow)
    for a, b in zip(jax.tree.leaves(fast), jax.tree.leaves(slow), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_run_folder_is_verified_in_a_worker(tmp_path, case):
    """verify_run: the run's best design (maybe a model's code) runs in a worker; the
    numbers that come back are those of verify_draws on the same problem and design."""
    from gencontrol_jax.search import DesignSettings, design, load_best

    plant, scenario, _ = case
    run = tmp_path / "run"
    design(
        plant,
        scenario,
        run_dir=run,
        settings=DesignSettings(population=8, generations=2, max_attempts=1, verify=False),
    )
    remote = gc.verify_run(run, {"inductance": 0.3}, draws=6, chunk=6)
    local = gc.verify_draws(
        Problem.build(plant, scenario), load_best(run), {"inductance": 0.3}, draws=6, chunk=6
    )
    np.testing.assert_allclose(remote.costs, local.costs, rtol=1e-6)
    assert remote.passed.tolist() == local.passed.tolist()
    np.testing.assert_allclose(remote.parameters["inductance"], local.parameters["inductance"])
