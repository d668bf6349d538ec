"""The fast RK4 path against diffrax references, and the float64 switch."""

import subprocess
import sys
import textwrap

import diffrax
import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.integrators import RK4, Diffrax


@pytest.fixture(scope="module")
def short_case():
    plant, _, _ = gc.paper_case()
    sc = gc.Scenario.build(
        t_end=0.3,
        control_period=50e-6,
        reference=100.0,
        exogenous={"input_voltage": 50.0, "load_resistance": [(0.0, 50.0), (0.25, 100.0)]},
    )
    return plant, sc


@pytest.mark.parametrize("name", ["smc_boundary_layer", "cascaded_pi"])
def test_rk4_error_bounded_against_adaptive_diffrax(short_case, nominal, name):
    plant, sc = short_case
    ctrl = gc.get_template(name).default(nominal)
    fast = gc.simulate(plant, ctrl, sc, record=True)
    ref = gc.simulate(
        plant,
        ctrl,
        sc,
        record=True,
        integrator=Diffrax(solver=diffrax.Tsit5(), rtol=1e-7, atol=1e-7),
    )
    y_fast = np.asarray(fast.trajectory["output"])
    y_ref = np.asarray(ref.trajectory["output"])
    i_fast = np.asarray(fast.trajectory["current"])
    i_ref = np.asarray(ref.trajectory["current"])
    assert np.max(np.abs(y_fast - y_ref)) < 0.02  # V, on a 100 V output
    assert np.max(np.abs(i_fast - i_ref)) < 0.05  # A, on a 16 A start-up peak
    for field in ("overshoot", "steady_state_error"):
        np.testing.assert_allclose(
            getattr(fast.metrics, field), getattr(ref.metrics, field), atol=2e-4
        )


def test_switched_rk4_against_fixed_step_diffrax(short_case, nominal):
    _, sc = short_case
    plant = gc.BoostSwitched(inductance=1e-3, capacitance=1100e-6, switching_frequency=20e3)
    ctrl = gc.get_template("smc_boundary_layer").default(nominal)
    fast = gc.simulate(plant, ctrl, sc, record=True, integrator=RK4(substeps=2))
    ref = gc.simulate(
        plant,
        ctrl,
        sc,
        record=True,
        integrator=Diffrax(solver=diffrax.Dopri5(), rtol=1e-7, atol=1e-7),
    )
    dy = np.abs(np.asarray(fast.trajectory["output"]) - np.asarray(ref.trajectory["output"]))
    assert np.max(dy) < 0.02


def test_float64_switch_changes_j_little():
    script = textwrap.dedent("""
        import jax, gencontrol_jax as gc
        plant, sc, _ = gc.paper_case()
        c = gc.get_template("smc_boundary_layer").default(gc.nominal_values(plant, sc))
        p = gc.Problem.build(plant, sc)
        print(gc.evaluate(p, c).cost, jax.numpy.zeros(()).dtype)
    """)
    out = {}
    for x64 in ("0", "1"):
        res = subprocess.run(
            [sys.executable, "-c", script],
            capture_output=True,
            text=True,
            env={**__import__("os").environ, "JAX_ENABLE_X64": x64},
            check=True,
        )
        j, dtype = res.stdout.split()
        out[x64] = (float(j), dtype)
    assert out["0"][1] == "float32" and out["1"][1] == "float64"
    assert abs(out["0"][0] - out["1"][0]) / out["1"][0] < 5e-4
