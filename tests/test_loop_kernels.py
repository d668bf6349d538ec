"""One kernel per simulation loop on a CPU: ``use_host_devices`` raises XLA:CPU's
small-while-loop threshold, the swarm's loop is then compiled as a single kernel, and
the numbers are the same as with the loop body's kernels run one by one. It also turns
XLA:CPU's MLIR fusion emitters off (faster compiles): the same bits as with them."""

import json
import os
import subprocess
import sys

import equinox as eqx
import jax
import pytest

import gencontrol_jax as gc
from gencontrol_jax import _devices
from gencontrol_jax.tuning import ParameterSpace, Problem, swarm_cost

OPTION = f"{_devices._LOOP}={_devices.LOOP_KERNEL_BYTES}"


def test_the_loop_option_joins_the_xla_flags_without_overriding_the_users():
    assert _devices._with_loop_kernels("") == f"--xla_backend_extra_options={OPTION}"
    assert _devices._with_loop_kernels("--xla_cpu_enable_fast_math=false") == (
        f"--xla_cpu_enable_fast_math=false --xla_backend_extra_options={OPTION}"
    )
    # the user's own extra options are kept, ours appended to the same flag
    merged = _devices._with_loop_kernels("--xla_backend_extra_options=a=1 --b")
    assert merged == f"--xla_backend_extra_options=a=1,{OPTION} --b"
    # a threshold the user set wins
    own = f"--xla_backend_extra_options={_devices._LOOP}=4096"
    assert _devices._with_loop_kernels(own) == own


def swarm_program(template: str, t_end: float, n: int, seed: int):
    """The swarm cost of ``n`` random particles on the paper case, as the tuner scores
    a generation (with every particle's metrics): ``(costs, one_kernel)``, where
    ``one_kernel`` says whether XLA compiled the simulation loop as a single kernel."""
    case = gc.paper_case(t_end=t_end)
    problem = Problem.build(*case)
    ctrl = gc.get_template(template).default(case.nominal_values())
    space = ParameterSpace.of(ctrl)
    z = jax.random.uniform(jax.random.key(seed), (n, space.dim))
    f = eqx.filter_jit(lambda z, sp, c, pr: swarm_cost(z, sp, c, pr, None, details=True))
    text = f.lower(z, space, ctrl, problem).compile().compiled.as_text()
    return [float(c) for c in f(z, space, ctrl, problem)[0]], "xla_cpu_small_call" in text


# the child: the same function in a fresh process with its own XLA flags
CHILD = """
import json, os, sys
sys.path.insert(0, sys.argv[1])
import gencontrol_jax as gc
gc.use_host_devices(1)
from test_loop_kernels import swarm_program
costs, one_kernel = swarm_program("smc_boundary_layer", 0.02, 6, 3)
out = {"costs": costs, "one_kernel": one_kernel}
flags = os.environ.get("XLA_FLAGS", "")
if len(sys.argv) > 2:  # the shipped configs' default designs, as evaluate's J
    from gencontrol_jax.config import PAPER_CASE, load_config
    from gencontrol_jax.controllers import templates_for
    for name in sys.argv[2].split(","):
        cfg = load_config(PAPER_CASE.parent / f"{name}.toml")
        problem = gc.Problem.build(*cfg.batch, cfg.objective)
        nominal = gc.nominal_values(cfg.plant, cfg.scenario)
        for t in templates_for(cfg.plant)[:2]:
            ev = gc.evaluate(problem, gc.get_template(t).default(nominal))
            out[f"{name}/{t}"] = [ev.cost, ev.member_costs.tolist(), ev.terms]
print(json.dumps({"results": out, "xla_flags": flags}))
"""


def _children(*runs: dict) -> list[dict]:
    """Each run (``loop_kernels``, and optionally ``fusion_emitters`` and ``configs``:
    the switches and the configs ``CHILD`` takes) in a child process of its own, all at
    once (their compiles are single-threaded; the results do not depend on what runs
    beside)."""
    procs = []
    for run in runs:
        env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
        env.update(
            GENCONTROL_LOOP_KERNELS=run["loop_kernels"],
            GENCONTROL_FUSION_EMITTERS=run.get("fusion_emitters", "0"),
            JAX_PLATFORMS="cpu",
        )
        configs = run.get("configs", "")
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    CHILD,
                    os.path.dirname(__file__),
                    *([configs] if configs else []),
                ],
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
        )
    outs = [proc.communicate(timeout=600) for proc in procs]
    for proc, (_, err) in zip(procs, outs, strict=True):
        assert proc.returncode == 0, err[-2000:]
    return [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]


def test_one_kernel_per_loop_gives_the_same_costs():
    on, off = (r["results"] for r in _children({"loop_kernels": "1"}, {"loop_kernels": "0"}))
    assert on["one_kernel"] and not off["one_kernel"]
    assert on["costs"] == pytest.approx(off["costs"], rel=1e-6)


@pytest.mark.skipif(
    os.environ.get(_devices.LOOP_ENV, "1") == "0", reason="loop kernels switched off"
)
def test_this_process_compiles_the_swarm_loop_as_one_kernel():
    """conftest.py calls use_host_devices(), as the CLI and the benchmarks do."""
    _, one_kernel = swarm_program("cascaded_pi", 0.01, 4, 0)
    assert one_kernel


def test_the_fusion_emitters_switch_changes_no_bit():
    """XLA:CPU's older emitters (the default here) and its MLIR fusion emitters: the
    same swarm costs and the same J, member costs and J terms of the shipped converter,
    motor and transfer-function configs' default designs, bit for bit."""
    configs = "paper_case,buck,pmsm,tf_second_order_delay"
    off, on = _children(
        {"loop_kernels": "1", "fusion_emitters": "0", "configs": configs},
        {"loop_kernels": "1", "fusion_emitters": "1", "configs": configs},
    )
    # each child really ran its way
    assert f"{_devices._FUSION}=false" in off["xla_flags"]
    assert _devices._FUSION not in on["xla_flags"]
    off, on = off["results"], on["results"]
    assert len(off) == len(on) > 6
    assert off == on


def test_the_fusion_emitters_flag_is_added_unless_the_user_set_it(monkeypatch):
    flag = f"{_devices._FUSION}=false"
    assert (
        _devices.cpu_flags(
            "", loop_kernels=False, opt_level=None, avx512=False, fusion_emitters=False
        )
        == flag
    )
    assert (
        _devices.cpu_flags(
            "", loop_kernels=False, opt_level=None, avx512=False, fusion_emitters=True
        )
        == ""
    )
    own = f"{_devices._FUSION}=true"
    assert (
        _devices.cpu_flags(
            own, loop_kernels=False, opt_level=None, avx512=False, fusion_emitters=False
        )
        == own
    )
    # the benchmarks' XLA-defaults baseline takes it out again, and only it
    ours = _devices.cpu_flags(
        "--a", loop_kernels=False, opt_level=None, avx512=False, fusion_emitters=False
    )
    assert _devices.xla_defaults(ours) == "--a"
    # this process (conftest.py calls use_host_devices) runs with it unless switched on
    user_set = _devices._FUSION in os.environ.get("XLA_FLAGS", "").replace(flag, "")
    if not _devices._switch(_devices.FUSION_ENV, "0") and not user_set:
        assert flag in os.environ["XLA_FLAGS"]
    # the environment switch
    count = "--xla_force_host_platform_device_count=1"  # (JAX's own device count untouched)
    monkeypatch.setenv("XLA_FLAGS", count)
    monkeypatch.setattr(_devices, "_backend_started", lambda: False)
    monkeypatch.setenv(_devices.FUSION_ENV, "1")
    gc.use_host_devices(1)
    assert _devices._FUSION not in os.environ["XLA_FLAGS"]
    monkeypatch.setenv(_devices.FUSION_ENV, "0")
    gc.use_host_devices(1)
    assert flag in os.environ["XLA_FLAGS"]
    monkeypatch.setenv("XLA_FLAGS", count)
    monkeypatch.setenv(_devices.FUSION_ENV, "")  # empty: the default (off)
    gc.use_host_devices(1)
    assert flag in os.environ["XLA_FLAGS"]


def test_use_host_devices_flags_keep_what_the_user_set():
    flags = _devices.cpu_flags(
        "", loop_kernels=False, opt_level=2, avx512=False, fusion_emitters=True
    )
    assert flags == "--xla_backend_optimization_level=2"
    own = "--xla_backend_optimization_level=3 --xla_cpu_prefer_vector_width=256"
    flags = _devices.cpu_flags(
        own, loop_kernels=True, opt_level=2, avx512=True, fusion_emitters=True
    )
    assert flags.startswith(own) and flags.count("optimization_level") == 1
    assert "vector_width=512" not in flags and OPTION in flags


def test_bad_optimisation_levels_are_refused(monkeypatch):
    monkeypatch.setenv(_devices.OPT_ENV, "fast")
    with pytest.raises(ValueError, match="GENCONTROL_XLA_OPT_LEVEL"):
        gc.use_host_devices()
    with pytest.raises(ValueError, match="opt_level"):
        gc.use_host_devices(opt_level=5)


def test_the_benchmarks_baseline_flags_undo_only_what_use_host_devices_added():
    user = "--xla_cpu_enable_fast_math=false --xla_backend_extra_options=a=1"
    ours = _devices.cpu_flags(
        user, loop_kernels=True, opt_level=2, avx512=False, fusion_emitters=True
    )
    assert _devices.xla_defaults(ours) == f"{user} --xla_backend_optimization_level=3"
    assert (
        _devices.xla_defaults(
            _devices.cpu_flags(
                "", loop_kernels=True, opt_level=None, avx512=False, fusion_emitters=False
            )
        )
        == ""
    )
