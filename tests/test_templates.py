"""Every template in the registry: builds, simulates, tunes to a stable loop; two meet the spec."""

import ast

import jax
import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.controllers import templates_for
from gencontrol_jax.tuning import Problem, evaluate, tune


@pytest.fixture(scope="module")
def problem(paper):
    return Problem.build(*paper)


@pytest.mark.parametrize("name", sorted(templates_for("BoostAveraged")))
def test_template_is_stable_somewhere_in_its_bounds(name, problem, nominal):
    cls = gc.get_template(name)
    ctrl = cls.default(nominal)
    source = gc.template_source(name)
    tree = ast.parse(source)
    assert [n.name for n in tree.body if isinstance(n, ast.ClassDef)] == [cls.__name__]
    assert ast.get_docstring(tree), f"{name}: the template file documents its control law"
    start = evaluate(problem, ctrl).cost
    res = tune(ctrl, problem, key=jax.random.key(0), population=16, generations=8)
    assert res.cost <= start + 1e-6  # the default gains seed the swarm
    ev = evaluate(problem, res.controller)
    assert not ev.metrics.summary()["diverged"], name
    assert np.all(ev.metrics.settled), f"{name}: tuned loop settles in every segment"


@pytest.mark.parametrize("name", ["cascaded_pi", "smc_boundary_layer"])
def test_small_swarm_meets_paper_spec(name, problem, nominal):
    ctrl = gc.get_template(name).default(nominal)
    res = tune(ctrl, problem, key=jax.random.key(0), population=24, generations=12)
    ev = evaluate(problem, res.controller)
    assert ev.spec["overshoot"]["value"] < 0.05
    assert ev.spec["steady_state_error"]["value"] < 0.02
    assert ev.passed


def test_unknown_template_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown template 'pid2'"):
        gc.get_template("pid2")


def test_missing_nominal_value_is_named():
    with pytest.raises(ValueError, match="needs the nominal value 'load_resistance'"):
        gc.get_template("smc").default({"input_voltage": 50.0, "reference": 100.0})
