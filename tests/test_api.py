"""The public facade: one shape for every ready-made case, every plant and registry
exported, and no exported name hiding a module of the package."""

import importlib
import inspect
import os
import pkgutil
import types

import numpy as np
import pytest

import gencontrol_jax as gc


def test_no_facade_name_shadows_a_module_of_the_package():
    modules = {info.name for info in pkgutil.iter_modules(gc.__path__)}
    for name, module in gc._LAZY.items():  # a name the facade imports from a module
        assert module is None or name not in modules, (
            f"gc.{name} (from {module}) would hide the module gencontrol_jax.{name}"
        )
    for name in modules:
        importlib.import_module(f"gencontrol_jax.{name}")
        assert isinstance(getattr(gc, name), types.ModuleType), name


def test_the_facade_exports_every_registered_plant_and_the_registries():
    for cls in gc.PLANTS.values():
        assert getattr(gc, cls.__name__) is cls
    assert gc.TEMPLATES and gc.get_template("smc") is not None
    assert all(getattr(gc, name, None) is not None for name in ("PLANTS", "TEMPLATES"))


def test_paper_and_tracking_cases_have_one_shape():
    paper = gc.paper_case()
    spec = gc.Spec(overshoot=0.2, settling_time=4.0)
    tf = gc.TransferFunctionPlant(num=[2.0], den=[1.0, 3.0, 2.0])
    tracking = gc.tracking_case(tf, spec)
    for case in (paper, tracking):
        assert isinstance(case, gc.Case)
        plant, scenario, objective = case
        assert isinstance(plant, gc.AbstractPlant) and isinstance(scenario, gc.Scenario)
        assert isinstance(objective, gc.Objective)
        assert case.nominal_values() == gc.nominal_values(plant, scenario)
    assert tracking.plant is tf and tracking.objective.spec == spec
    assert paper.objective == gc.Objective()  # the paper's spec and weights


def test_a_case_unpacks_into_the_problem_and_design_arguments(key):
    case = gc.paper_case(t_end=0.02)
    ctrl = gc.get_template("cascaded_pi").default(case.nominal_values())
    a = gc.evaluate(gc.Problem.build(*case), ctrl)
    b = gc.evaluate(case.problem(), ctrl)
    assert np.array_equal(np.asarray(a.cost), np.asarray(b.cost))
    from gencontrol_jax.search import design

    params = list(inspect.signature(design).parameters)
    assert params[:3] == ["plant", "scenario", "objective"]
    build = list(inspect.signature(gc.Problem.build).parameters)
    assert build[:3] == ["plant", "scenario", "objective"]


@pytest.mark.parametrize("fn", [gc.evaluate, gc.tune])
def test_evaluate_and_tune_take_the_problem_first(fn):
    assert list(inspect.signature(fn).parameters)[:2] == ["problem", "controller"]


def test_the_facade_lists_every_re_export_in_all():
    import re
    from pathlib import Path

    source = Path(gc.__file__).read_text()
    imported = set(re.findall(r"^    from \S+ import \S+ as (\S+)$", source, re.M))
    assert set(gc.__all__) == imported == set(gc._LAZY)  # static tools see what runs
    assert all(hasattr(gc, name) for name in gc.__all__)


_LAZY_IMPORT = """
import os, sys
import gencontrol_jax as gc
from gencontrol_jax import cli, search
from gencontrol_jax.search import worker
assert gc.use_host_devices(3) == 3
light = sorted(m for m in ("jax", "equinox", "numpy") if m in sys.modules)
print(light, os.environ["JAX_NUM_CPU_DEVICES"])
import jax
print(len(jax.devices("cpu")))
print(gc.metrics.Metrics is gc.Metrics, search.design.__module__, callable(gc.paper_case))
try:
    gc.no_such_name
except AttributeError as e:
    print("AttributeError:", e)
namespace = {}
exec("from gencontrol_jax import *", namespace)
print(sorted(set(gc.__all__) - set(namespace)), set(gc.__all__) <= set(dir(gc)))
namespace = {}
exec("from gencontrol_jax.search import *", namespace)
print(sorted(set(search._LAZY) - set(namespace)))
"""


def test_the_package_imports_its_names_when_used():
    """``import gencontrol_jax`` (and the worker module, and the host devices' set-up:
    the ``gencontrol`` command's first steps) imports no JAX, so the command can start
    its first candidate worker at once; every public name, submodule (``gc.metrics``)
    and ``import *`` still works, the device count reaches JAX, and an unknown name is
    an AttributeError."""
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    out = subprocess.run(
        [sys.executable, "-c", _LAZY_IMPORT], capture_output=True, text=True, env=env, check=True
    ).stdout.splitlines()
    assert out[0] == "[] 3"
    assert out[1] == "3"
    assert out[2] == "True gencontrol_jax.search.loop True"
    assert out[3].startswith("AttributeError:") and "no_such_name" in out[3]
    assert out[4] == "[] True"
    assert out[5] == "[]"
