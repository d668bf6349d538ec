"""The benchmark's numba baseline computes the same closed loop as the JAX simulator:
float64 against float64 to rounding, float32 against float32 to float32's drift."""

import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.tuning import Problem

pytest.importorskip("numba", reason="numba is the optional 'bench' extra: pip install .[bench]")
sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
from numba_baseline import OUTPUTS, closed_loop, lane_inputs

# (kv A/V, K, phi A): the template's default and two others, all in the linear layer
GAINS = np.array([[1.0, 0.05, 1.0], [0.5, 0.02, 2.0], [2.0, 0.1, 0.5]])


def _lanes_and_jax():
    """Two batch members (nominal, L C V_in all low) x three gain sets, both ways."""
    plant, scenario, _ = gc.paper_case()
    template = gc.get_template("smc_boundary_layer").default(gc.nominal_values(plant, scenario))
    plants, scenarios = gc.uncertainty_batch(
        plant, scenario, {"inductance": 0.3, "capacitance": 0.3, "input_voltage": 0.2}
    )
    problem = Problem.build(*jax.tree.map(lambda a: a[:2], (plants, scenarios)))
    f = jnp.result_type(float)
    gains = tuple(jnp.asarray(GAINS[:, i], f) for i in range(3))
    controllers = eqx.tree_at(lambda c: (c.kv, c.K, c.phi), template, gains)
    want = []
    for i in range(problem.batch_size):
        member_plant, member_scenario = problem.member(i)
        for j in range(len(GAINS)):
            run = gc.simulate(
                member_plant, jax.tree.map(lambda a, j=j: a[j], controllers), member_scenario
            )
            m = run.metrics
            want.append([*np.asarray(run.final_state), float(m.itae), float(m.duty_variation)])
            assert not bool(m.diverged)
    return lane_inputs(problem, controllers), np.array(want)


def test_numba_loop_matches_jax_float64():
    with jax.enable_x64(True):
        args, want = _lanes_and_jax()
    got = closed_loop(*args, dtype=np.float64)
    assert got.shape == (6, len(OUTPUTS))
    np.testing.assert_allclose(got[:, :4], want, rtol=1e-9, atol=1e-12)


def test_numba_loop_matches_jax_float32():
    args, want = _lanes_and_jax()
    assert want.dtype == np.float64 and args[0].shape == (6, 8)
    got = closed_loop(*args, dtype=np.float32)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got[:, :3], want[:, :3], rtol=2e-4)
    np.testing.assert_allclose(got[:, 3], want[:, 3], rtol=5e-3)  # sum of 15,000 |du|
