"""C export (:mod:`gencontrol_jax.codegen`): the generated C99 is the controller.

Every file pair is compiled by the system C compiler (``-std=c99 -Wall -Wextra
-pedantic -Werror``) and driven through ctypes with the measurements of a recorded
closed-loop run: its commands match the JAX controller's to 1e-5 relative (float32), for
every template in the registry and for a tuned paper-case design, and the closed loop
with the C step in place of the JAX one gives the same metrics.
"""

import ast
import ctypes
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.codegen import (
    CCode,
    UnsupportedPrimitive,
    controller_cost,
    generate_c,
    measurement_names,
)
from gencontrol_jax.codegen.validate import UnsafeC, validate_c
from gencontrol_jax.config import build_config
from gencontrol_jax.controllers import TEMPLATES, AbstractController, Bound, gain
from gencontrol_jax.plants import PLANTS
from gencontrol_jax.scenario import truncated

CC = shutil.which("cc") or shutil.which("gcc")
# CI sets GENCONTROL_REQUIRE_CC=1 (.ci/run installs gcc): there a missing compiler fails
needs_cc = pytest.mark.skipif(
    CC is None and not os.environ.get("GENCONTROL_REQUIRE_CC"),
    reason="no C compiler on PATH (Debian: apt-get install gcc)",
)
FLAGS = ("-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2")
RTOL = 1e-5  # float32 C against the float32 JAX controller
REFERENCE_FRACTIONS = {"overshoot", "undershoot", "peak_deviation", "steady_state_error"}
_CTYPES = {
    "float": ctypes.c_float,
    "double": ctypes.c_double,
    "int": ctypes.c_int,
    "unsigned int": ctypes.c_uint,
    "long long": ctypes.c_longlong,
    "unsigned long long": ctypes.c_ulonglong,
}

# The paper case's adaptive SMC after a short PSO tune over the uncertainty corners
# (population 16, 12 generations, key 0: J 1.22 on the batch; spec met on the nominal
# case), written out so that CI needs no runs/ folder.
PAPER_GAINS = {"kv": 10.0, "K0": 0.102, "phi": 1.64, "gamma_K": 28.5, "gamma_i": 2510.0}


def compile_c(code: CCode, folder: Path) -> Path:
    """The file pair as a shared library (the warning flags of the issue, plus -fPIC)."""
    _, source = code.write(folder)
    lib = folder / f"lib{code.name}.so"
    res = subprocess.run(
        [CC, *FLAGS, "-fPIC", "-shared", str(source), "-o", str(lib), "-lm"],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    return lib


class CDriver:
    """A compiled controller called through ctypes; its state lives in a C struct."""

    def __init__(self, code: CCode, lib: Path):
        real = _CTYPES[code.precision]
        fields = []
        for name, shape, ctype in code.state:
            t = _CTYPES[ctype]
            for d in reversed(shape):
                t = t * d
            fields.append((name, t))

        class Meas(ctypes.Structure):
            _fields_ = [(field, real) for _, field in code.fields]

        class State(ctypes.Structure):
            _fields_ = fields or [("unused", ctypes.c_ubyte)]

        self.code, self.meas, self.state = code, Meas(), State()
        self.lib = ctypes.CDLL(str(lib))
        args = [ctypes.POINTER(State), ctypes.POINTER(Meas), real]
        self._init = getattr(self.lib, f"{code.name}_init")
        self._init.argtypes, self._init.restype = args, None
        self._step = getattr(self.lib, f"{code.name}_step")
        self._step.argtypes, self._step.restype = args, real

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(name for name, _ in self.code.fields)

    def _load(self, meas) -> None:
        for name, field in self.code.fields:
            setattr(self.meas, field, float(meas[name]))

    def init(self, meas, ref) -> None:
        self._load(meas)
        self._init(ctypes.byref(self.state), ctypes.byref(self.meas), float(ref))

    def step(self, meas, ref) -> float:
        self._load(meas)
        return self._step(ctypes.byref(self.state), ctypes.byref(self.meas), float(ref))

    def state_values(self) -> np.ndarray:
        out = [np.ravel(np.ctypeslib.as_array(getattr(self.state, n))) if s else
               [getattr(self.state, n)] for n, s, _ in self.code.state]  # fmt: skip
        return np.concatenate([np.asarray(o, float) for o in out]) if out else np.zeros(0)

    def set_state(self, values) -> None:
        i = 0
        for name, shape, _ in self.code.state:
            n = int(np.prod(shape, dtype=int))
            if shape:
                np.ctypeslib.as_array(getattr(self.state, name))[...] = np.reshape(
                    values[i : i + n], shape
                )
            else:
                setattr(self.state, name, type(getattr(self.state, name))(values[i].item()))
            i += n

    def run(self, meas: dict, ref: np.ndarray) -> np.ndarray:
        """Commands over a measurement sequence (``init`` with the first sample)."""
        self.init({k: v[0] for k, v in meas.items()}, ref[0])
        return np.array(
            [self.step({k: v[i] for k, v in meas.items()}, ref[i]) for i in range(len(ref))]
        )


class CStep(AbstractController):
    """The compiled controller in the library's closed loop: each period calls the C
    step through ``jax.pure_callback``, the C state travelling as one array."""

    unused: jax.Array  # a controller declares at least one bounded gain
    driver: CDriver = eqx.field(static=True)

    @classmethod
    def default(cls, nominal):
        raise NotImplementedError("CStep wraps a compiled C step: build it with its driver")

    def bounds(self):
        return {"unused": Bound(0.0, 1.0)}

    def _meas(self, meas):
        return tuple(meas[n] for n in self.driver.names)

    def init_state(self, meas, ref):
        f = jnp.result_type(float)

        def host(ref, *m):
            self.driver.init(dict(zip(self.driver.names, m)), ref)
            return self.driver.state_values().astype(f)

        shape = jax.ShapeDtypeStruct((self.driver.code.state_size,), f)
        return jax.pure_callback(host, shape, ref, *self._meas(meas))

    def __call__(self, meas, ref, state, dt):
        f = jnp.result_type(float)

        def host(state, ref, *m):
            self.driver.set_state(np.asarray(state, float))
            u = self.driver.step(dict(zip(self.driver.names, m)), ref)
            return np.asarray(u, f), self.driver.state_values().astype(f)

        shapes = (jax.ShapeDtypeStruct((), f), jax.ShapeDtypeStruct(state.shape, f))
        return jax.pure_callback(host, shapes, state, ref, *self._meas(meas))


def recorded_run(plant, controller, scenario):
    """A closed-loop run of the JAX controller: its result, the measurements it was fed
    each period, the references and its commands."""
    res = gc.simulate(plant, controller, scenario, record=True)
    traj = res.trajectory
    meas = jax.vmap(plant.measure)(traj["state"], traj["exogenous"])
    meas = {k: np.asarray(v, float) for k, v in meas.items()}
    return res, meas, np.asarray(traj["reference"], float), np.asarray(traj["command"], float)


def assert_commands_match(u_c, u_jax, rtol=RTOL):
    """Relative to each command, with the command's range as the floor near zero."""
    scale = max(float(np.max(np.abs(u_jax))), 1e-12)
    np.testing.assert_allclose(u_c, u_jax, rtol=rtol, atol=rtol * scale)


def assert_same_metrics(m_c, m_jax, dt: float, rtol=1e-4):
    """The metrics of two closed loops whose commands differ by float32 rounding (XLA may
    contract a multiply-add into an FMA, C does not): every flag equal, every number to
    ``rtol``, a fraction of the reference to 1e-5 as well (1000 times below the spec's
    limits) and a time to one control period."""
    a, b = m_c.summary(), m_jax.summary()
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], bool):
            assert a[key] == b[key], key
            continue
        atol = 1e-5 if key in REFERENCE_FRACTIONS else dt if "time" in key else 0.0
        np.testing.assert_allclose(float(a[key]), float(b[key]), rtol=rtol, atol=atol, err_msg=key)


def template_case(name: str, periods: int = 3000):
    """The first registered plant ``name`` is written for, on its default case."""
    cls = TEMPLATES[name]
    kind = next(k for k, p in PLANTS.items() if cls.fits(p))
    cfg = build_config({"plant": {"type": kind}})
    scenario = truncated(cfg.scenario, min(periods, cfg.scenario.n_periods))
    nominal = gc.nominal_values(cfg.plant, scenario)
    return cfg.plant, scenario, nominal, cls.default(nominal)


def check_c_is_the_controller(plant, scenario, nominal, ctrl, folder, name):
    res, meas, ref, u_jax = recorded_run(plant, ctrl, scenario)
    code = generate_c(ctrl, nominal, name=name, measurements=measurement_names(plant, scenario))
    assert sorted(n for n, _ in code.fields) == sorted(meas)
    validate_c(code.header, code.source, code.name, code.precision)  # what the parent accepts
    driver = CDriver(code, compile_c(code, folder))
    assert_commands_match(driver.run(meas, ref), u_jax)
    closed = gc.simulate(plant, CStep(gain(0.5), CDriver(code, folder / f"lib{name}.so")), scenario)
    assert_same_metrics(closed.metrics, res.metrics, scenario.control_period)
    return code


@needs_cc
@pytest.mark.parametrize("name", list(TEMPLATES))
def test_every_template_in_c_is_the_jax_controller(name, tmp_path):
    plant, scenario, nominal, ctrl = template_case(name)
    code = check_c_is_the_controller(plant, scenario, nominal, ctrl, tmp_path, name)
    cost = controller_cost(ctrl, nominal, measurements=measurement_names(plant, scenario))
    assert cost.ops_per_step == code.ops_per_step and cost.state_size == code.state_size
    assert f"Cost per step: {code.ops_per_step} operations" in code.header


@needs_cc
def test_paper_case_design_in_c_is_the_jax_controller(paper, nominal, tmp_path):
    plant, scenario, _ = paper
    ctrl = gc.get_template("adaptive_smc").default(nominal)
    ctrl = eqx.tree_at(lambda c: [getattr(c, k) for k in PAPER_GAINS], ctrl,
                       [gain(v) for v in PAPER_GAINS.values()])  # fmt: skip
    code = check_c_is_the_controller(plant, scenario, nominal, ctrl, tmp_path, "adaptive_smc")
    for key, value in PAPER_GAINS.items():
        assert f"{key} = {np.float32(value)!s}" in code.header
    assert "Control period: 5e-05 s" in code.header and code.state_size == 2


class Kitchen(AbstractController):
    """A meaningless law that uses what typical candidates use: calls, ``cond`` on a
    run-time predicate, a ``fori_loop``, ``relu``/``sigmoid`` (custom JVPs), the math
    functions, integer powers, array, integer, boolean and 2-D state, and state and
    measurement names that are not C identifiers."""

    k: jax.Array
    w: jax.Array  # a vector gain

    @classmethod
    def default(cls, nominal):
        return cls(k=gain(2.0), w=gain([0.2, -0.5, 0.7]))

    def bounds(self):
        return {"k": Bound(0.1, 10.0), "w": Bound(-1.0, 1.0)}

    def init_state(self, meas, ref):
        f = ref.dtype
        return {
            "hist": jnp.zeros(3, f) + meas["y"],
            "count": jnp.zeros((), jnp.int32),
            "on*/": jnp.zeros((), bool),
            "m": (jnp.eye(2, dtype=f), ref),
        }

    def __call__(self, meas, ref, state, dt):
        y, v = meas["y"], meas["v-in"]
        e = ref - y
        hist = jnp.concatenate([state["hist"][1:], e[None]])
        energy = jax.lax.fori_loop(0, 3, lambda i, acc: acc + hist[i] ** 2, jnp.zeros_like(e))
        branch = jax.lax.cond(
            e > 0,
            lambda a: jnp.tanh(a) * self.k,
            lambda a: jnp.exp(-a) - 1.0,
            jnp.dot(self.w, hist),
        )
        u = branch + jax.nn.relu(v - 1.0) + jnp.log1p(jnp.abs(e)) + jnp.sqrt(v) * jnp.sign(e)
        u = u + 1e-3 * e**3 + (v + 1.0) ** -2 + jax.nn.sigmoid(e) + 0.1 * energy
        u = jnp.where(state["on*/"], jnp.clip(u, -5.0, 5.0), jnp.maximum(u, -1.0))
        m = 0.999 * state["m"][0] @ jnp.array([[1.0, dt], [0.0, 1.0]])
        u = u + m[0, 1] + 0.01 * jnp.floor(v) + jnp.log(v) + 1e-3 * state["m"][1]
        count = state["count"] + (e > 0).astype(jnp.int32)
        u = u + 1e-3 * count.astype(y.dtype)
        pair = jnp.stack([e, v])
        u = u + 1e-3 * jnp.sum(jnp.tile(pair, 2)) + 1e-2 * jnp.max(pair) - jnp.unstack(pair)[1]
        return u, {"hist": hist, "count": count, "on*/": count % 2 == 1, "m": (m, ref)}


def _kitchen_inputs(n=400, seed=0):
    rng = np.random.default_rng(seed)
    meas = {
        "y": np.cumsum(rng.normal(0, 0.3, n)).astype(np.float32),
        "v-in": rng.uniform(0.5, 4.0, n).astype(np.float32),
    }
    return meas, np.where(np.arange(n) < n // 2, 1.0, -0.5).astype(np.float32)


def _jax_commands(ctrl, meas, ref, dt):
    step = jax.jit(lambda m, r, s: ctrl(m, r, s, dt))
    state = ctrl.init_state({k: v[0] for k, v in meas.items()}, jnp.asarray(ref[0]))
    out = []
    for i in range(len(ref)):
        u, state = step({k: jnp.asarray(v[i]) for k, v in meas.items()}, jnp.asarray(ref[i]), state)
        out.append(float(u))
    return np.asarray(out)


@needs_cc
def test_typical_candidate_primitives_compile_and_match(tmp_path):
    ctrl = Kitchen(k=gain(2.0), w=gain([0.2, -0.5, 0.7]))
    nominal = {"control_period": 1e-3}
    code = generate_c(ctrl, nominal, name="kitchen", measurements=("y", "v-in"))
    assert ("v-in", "v_in") in code.fields
    assert {n for n, _, _ in code.state} == {"hist", "count", "on", "m_0", "m_1"}
    assert "*/" not in code.header.replace("*/\n#ifndef", "").split("#endif")[0][3:-3]
    meas, ref = _kitchen_inputs()
    driver = CDriver(code, compile_c(code, tmp_path))
    assert_commands_match(driver.run(meas, ref), _jax_commands(ctrl, meas, ref, 1e-3))
    # the integer and boolean state leaves are C ints
    assert dict((n, t) for n, _, t in code.state)["count"] == "int"


@needs_cc
def test_double_precision_compiles_and_tracks_the_float32_controller(tmp_path):
    plant, scenario, nominal, ctrl = template_case("pid_rolloff")
    _, meas, ref, u_jax = recorded_run(plant, ctrl, scenario)
    code = generate_c(ctrl, nominal, name="pid_d", precision="double", measurements=("y",))
    assert "double pid_d_step(pid_d_state *state" in code.header
    assert not re.findall(r"[0-9]f\b|fmaxf|fminf", code.source)  # no float literal or call
    u_c = CDriver(code, compile_c(code, tmp_path)).run(meas, ref)
    assert_commands_match(u_c, u_jax, rtol=1e-4)  # float32 rounding of the JAX loop only


class Sorted(AbstractController):
    k: jax.Array

    @classmethod
    def default(cls, nominal):
        return cls(k=gain(1.0))

    def bounds(self):
        return {"k": Bound(0.1, 10.0)}

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        return self.k * jnp.sort(jnp.stack([meas["y"], ref]))[0], state


class Lookup(Sorted):
    def __call__(self, meas, ref, state, dt):
        table = jnp.array([0.1, 0.2, 0.3])
        return self.k * table[jnp.clip(meas["y"], 0, 2).astype(jnp.int32)], state


def test_an_uncovered_primitive_is_named():
    nominal = {"control_period": 1e-3}
    with pytest.raises(UnsupportedPrimitive, match=r"primitive 'sort'.*covered: .*tanh"):
        generate_c(Sorted(k=gain(1.0)), nominal)
    with pytest.raises(UnsupportedPrimitive, match=r"indices known only at run time"):
        controller_cost(Lookup(k=gain(1.0)), nominal)
    with pytest.raises(ValueError, match="C identifier"):
        generate_c(Sorted(k=gain(1.0)), nominal, name="my controller")
    with pytest.raises(ValueError, match="precision"):
        generate_c(Sorted(k=gain(1.0)), nominal, precision="half")


def test_cost_of_every_template_is_reported(nominal):
    costs = {}
    for name in ("smc", "adaptive_smc", "cascaded_pi", "super_twisting"):
        ctrl = gc.get_template(name).default(nominal)
        costs[name] = gc.controller_cost(ctrl, nominal)
        json.dumps(costs[name].to_dict())
    assert costs["smc"].state_size == 0 and costs["adaptive_smc"].state_size == 2
    assert costs["adaptive_smc"].state == {"K": (), "i_hat": ()}
    assert costs["smc"].op_counts["math function"] == 0  # sign is a min/max/abs/sign op
    assert costs["super_twisting"].op_counts["math function"] == 1  # its sqrt
    # the adaptive law costs more than the plain boundary layer it extends
    assert costs["adaptive_smc"].ops_per_step > costs["smc"].ops_per_step > 0


@needs_cc
def test_cli_exports_the_best_design_of_a_run(paper, tmp_path, capsys):
    from gencontrol_jax.cli import main
    from gencontrol_jax.search import DesignSettings, RunStore, design, load_best

    plant, scenario, _ = paper
    short = truncated(scenario, 2000)
    run = tmp_path / "run"
    design(
        plant,
        short,
        run_dir=run,
        settings=DesignSettings(
            start="adaptive_smc",
            population=4,
            generations=2,
            max_attempts=1,
            verify=False,
            baselines=(),
        ),
    )
    out = tmp_path / "out"
    assert main(["export", str(run), "--c", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "controller.h" in printed and "operations per step" in printed
    header, source = (out / "controller.h").read_text(), (out / "controller.c").read_text()
    assert "typedef struct {\n    float y;\n    float v_out;\n    float i_L;" in header
    # the worker's export is the in-process export of the run's best controller
    best = load_best(run)
    doc = ast.get_docstring(ast.parse((run / "best" / "controller.py").read_text()))
    code = generate_c(
        best,
        gc.nominal_values(plant, short),
        measurements=measurement_names(plant, short),
        description=doc.strip().split("\n")[0],
    )
    assert (code.header, code.source) == (header, source)
    driver = CDriver(code, compile_c(code, tmp_path / "build"))
    _, meas, ref, u_jax = recorded_run(plant, best, short)
    assert_commands_match(driver.run(meas, ref), u_jax)
    # the design loop recorded the cost of the candidate
    (attempt,) = RunStore(run).attempts()
    assert attempt.summary["controller_cost"]["ops_per_step"] == code.ops_per_step
    assert attempt.summary["controller_cost"]["state_size"] == 2
    assert main(["export", str(tmp_path / "nothing"), "--c", str(out)]) == 2


def test_a_spec_can_limit_the_operations_per_step(tmp_path):
    """``Spec(operations_per_step=N)``: every candidate's traced law is counted in its
    worker; one over the limit fails the verdict, naming its count; one within passes
    with the cost among its checks. A config takes it as ``[spec] operations_per_step``."""
    from gencontrol_jax.config import ConfigError
    from gencontrol_jax.search import DesignSettings, design

    plant, scenario, _ = gc.paper_case(t_end=0.05)
    settings = DesignSettings(population=8, generations=2, max_attempts=1, verify=False)
    runs = {}
    for limit in (10, 100):
        res = design(
            plant,
            scenario,
            run_dir=tmp_path / f"limit{limit}",
            objective=gc.Objective(spec=gc.Spec(operations_per_step=limit)),
            settings=settings,
        )
        runs[limit] = res.history.attempts[0]
    tight, loose = runs[10], runs[100]
    ops = tight.summary["controller_cost"]["ops_per_step"]
    assert ops > 10
    assert not tight.diagnosis.passed and tight.diagnosis.has("too_costly")
    assert f"fails on the controller's cost: operations per step {ops}" in (
        tight.diagnosis.verdict.text()
    )
    check = loose.diagnosis.verdict.get(gc.CheckKind.CONTROLLER_COST)
    assert check is not None and check.passed and check.cost == ops
    with pytest.raises(ValueError, match="operations_per_step"):
        gc.Spec(operations_per_step=0)
    with pytest.raises(ConfigError, match=r"spec\.operations_per_step"):
        build_config({"spec": {"operations_per_step": 2.5}})
    assert (
        build_config({"spec": {"operations_per_step": 200}}).objective.spec.operations_per_step
        == 200
    )


@pytest.mark.parametrize(
    ("forged", "word"),
    [
        ('#include "/etc/passwd"', "not written by the generator"),
        ('    system("rm -rf ~");', "not written by the generator"),
        ("    const float t98 = system(0);", "not a local"),
        ("    const float t98 = *(&t0 + 100);", "unexpected text"),
        ("    state->K[7] = 1.0f;", "out of bounds"),
        ("    state->secret = 1.0f;", "not a field"),
        ("    const float t98 = meas;", "other than as meas->field"),
        ("    const float t98 = expf;", "other than as a call"),
        ('    __asm__("nop");', "not written by the generator"),
        ("*/ int x;", "never opened"),
        ("    const float t98 = 1.0f; // a line comment", "line comments"),
        ("    const float t0 = 1.0f;", "declared twice"),
        ("    const float t98 = (char *)0;", "type name outside a cast"),
    ],
)
def test_the_parent_refuses_c_the_generator_would_not_write(paper, nominal, forged, word):
    """A worker that untrusted code took over could answer any text: the design process
    writes the C only if every line has a shape of the generator's (arithmetic over the
    function's locals, the declared struct fields and <math.h> functions)."""
    ctrl = gc.get_template("adaptive_smc").default(nominal)
    code = generate_c(ctrl, nominal, name="ctl", measurements=("y", "v_out", "i_L", "v_in"))
    validate_c(code.header, code.source, "ctl", "float")  # the genuine text passes
    lines = code.source.splitlines()
    at = max(i for i, line in enumerate(lines) if line.strip().startswith("return"))
    forged_source = "\n".join([*lines[:at], forged, *lines[at:]])
    with pytest.raises(UnsafeC, match=re.escape(word)):
        validate_c(code.header, forged_source, "ctl", "float")
    with pytest.raises(UnsafeC):
        validate_c(code.header + "\nvoid evil(void);\n", code.source, "ctl", "float")
