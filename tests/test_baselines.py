"""The benchmark's numpy baseline computes the same closed loop as the JAX simulator."""

import sys
from pathlib import Path

import numpy as np

import gencontrol_jax as gc

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))
from baselines import numpy_loop, paper_case_inputs, scipy_loop


def test_numpy_and_scipy_loops_match_jax(paper, nominal):
    plant, scenario, _ = paper
    ctrl = gc.get_template("smc_boundary_layer").default(nominal)
    y_jax = np.asarray(gc.simulate(plant, ctrl, scenario, record=True).trajectory["output"])
    p, g, sched, x0 = paper_case_inputs(nominal, ctrl)
    y_np = numpy_loop(p, g, sched, scenario.n_periods, scenario.control_period, x0)
    assert np.max(np.abs(y_np - y_jax)) < 0.02  # float64 loop vs float32 JAX
    n = 2000
    y_sp = scipy_loop(p, g, sched, n, scenario.control_period, x0)
    assert np.max(np.abs(y_sp - y_jax[:n])) < 0.05
