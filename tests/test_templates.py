"""Every template in the registry: loads through the sandbox and runs on every plant it
applies to (each plant's own default case); the boost templates tune to a stable loop;
two meet the paper's spec."""

import ast

import jax
import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.config import build_config
from gencontrol_jax.controllers import TEMPLATES, templates_for
from gencontrol_jax.plants import PLANTS, AbstractBoost, AbstractConverter
from gencontrol_jax.scenario import truncated
from gencontrol_jax.search.restricted import check_source, load_controller_class
from gencontrol_jax.tuning import Problem, evaluate, tune

PAIRS = [(kind, name) for kind, cls in PLANTS.items() for name in templates_for(cls)]


@pytest.mark.parametrize(("kind", "name"), PAIRS)
def test_template_runs_on_every_plant_it_applies_to(kind, name):
    cfg = build_config({"plant": {"type": kind}})
    source = gc.template_source(name)
    assert check_source(source).ok
    cls = load_controller_class(source)  # as the design loop loads it: restricted
    assert cls.fits(cfg.plant) and cls.__name__ == TEMPLATES[name].__name__
    ctrl = cls.default(gc.nominal_values(cfg.plant, cfg.scenario))
    res = gc.simulate(cfg.plant, ctrl, truncated(cfg.scenario, 200), record=True)
    assert np.all(np.isfinite(np.asarray(res.trajectory["command"]))), (kind, name)
    assert not bool(res.metrics.diverged), (kind, name)


def test_families_are_types():
    """A template applies to a plant by subclassing, never by a class-name string."""
    assert set(templates_for(gc.BoostAveraged)) >= {"smc", "cascaded_pi", "pi_voltage"}
    assert "smc" not in templates_for(PLANTS["buck"])  # a sliding-mode law written for boosts
    assert "cascaded_pi" in templates_for(PLANTS["buck_boost_switched"])
    assert templates_for(PLANTS["tf"]) == (
        "pi",
        "pid",
        "lead_lag",
        "pid_2dof",
        "pid_rolloff",
        "double_lead",
        "pi_notch",
    )
    for name, cls in TEMPLATES.items():
        assert isinstance(cls.family, type | tuple), name
    assert issubclass(PLANTS["buck"], AbstractConverter)
    assert not issubclass(PLANTS["buck"], AbstractBoost)

    class NewTopology(PLANTS["buck"]):  # a new converter class: the ladder applies at once
        pass

    assert templates_for(NewTopology) == templates_for(PLANTS["buck"])


@pytest.fixture(scope="module")
def problem(paper):
    return Problem.build(*paper)


@pytest.mark.parametrize("name", sorted(templates_for(gc.BoostAveraged)))
def test_template_is_stable_somewhere_in_its_bounds(name, problem, nominal):
    cls = gc.get_template(name)
    ctrl = cls.default(nominal)
    source = gc.template_source(name)
    tree = ast.parse(source)
    assert [n.name for n in tree.body if isinstance(n, ast.ClassDef)] == [cls.__name__]
    assert ast.get_docstring(tree), f"{name}: the template file documents its control law"
    start = evaluate(problem, ctrl).cost
    res = tune(problem, ctrl, key=jax.random.key(0), population=16, generations=8)
    assert res.cost <= start + 1e-6  # the default gains seed the swarm
    ev = evaluate(problem, res.controller)
    assert not ev.metrics.summary()["diverged"], name
    assert np.all(ev.metrics.settled), f"{name}: tuned loop settles in every segment"


@pytest.mark.parametrize("name", ["cascaded_pi", "smc_boundary_layer"])
def test_small_swarm_meets_paper_spec(name, problem, nominal):
    ctrl = gc.get_template(name).default(nominal)
    res = tune(problem, ctrl, key=jax.random.key(0), population=24, generations=12)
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


def test_default_is_part_of_the_controller_interface():
    """``default(nominal)`` is an abstract classmethod of AbstractController: every
    template defines it, a class without it cannot be built, and a candidate without it
    fails at its construct stage with a one-line reason."""
    import jax
    import jax.numpy as jnp

    from gencontrol_jax.controllers import AbstractController, Bound
    from gencontrol_jax.search.attempt import CandidateFailure, smoke

    assert "default" in AbstractController.__abstractmethods__
    for name, cls in gc.TEMPLATES.items():
        assert not getattr(cls.default, "__isabstractmethod__", False), name

    class NoDefault(AbstractController):
        k: jax.Array

        def bounds(self):
            return {"k": Bound(0.0, 1.0)}

        def init_state(self, meas, ref):
            return jnp.zeros(())

        def __call__(self, meas, ref, state, dt):
            return self.k, state

    with pytest.raises(TypeError, match="abstract method default"):
        NoDefault(k=jnp.asarray(0.5))
    plant, scenario, _ = gc.paper_case()
    with pytest.raises(CandidateFailure, match=r"defines no default\(cls, nominal\)"):
        smoke(
            NoDefault, gc.nominal_values(plant, scenario), plant, scenario, periods=1, n_gain_sets=1
        )
