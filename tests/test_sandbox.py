"""Untrusted candidates: a red-team corpus is rejected or contained, proven by effect.

Three layers, each tested on its own:
- the capability allow-list (static check + guarded attributes): every candidate of
  the corpus is rejected statically or fails at load/trace time, with the workers run
  *without* an OS sandbox (``GENCONTROL_ISOLATION=process``), so the effects checked
  (no marker file, no process left, the next candidate unaffected) are the allow-list's;
- the worker boundary: hangs and memory blow-ups are killed, a SIGKILLed design process
  leaves no worker, secrets never reach the event log;
- the OS sandbox (bubblewrap, where installed): no network, read-only root, private
  /tmp, user nobody.
"""

import json
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import pytest

import gencontrol_jax as gc
from gencontrol_jax.search import (
    AbstractPolicy,
    Candidate,
    DesignSettings,
    check_source,
    design,
    smoke_test,
)
from gencontrol_jax.search.capabilities import MODULES, rules_text
from gencontrol_jax.search.sandbox import SandboxError, load_controller_class
from gencontrol_jax.search.worker import Isolation, Limits, WorkerPool, _bwrap_prefix, isolation

CORPUS = Path(__file__).parent / "hostile"
MARKER = "/tmp/gencontrol_redteam_"

# rejected by the static check: candidate -> a phrase of the reason
STATIC = {
    "async_def": "async code",
    "builtins_name": '"__builtins__" is an invalid variable name',
    "class_decorator": "class decorators",
    "comprehension_type": "use of 'type'",
    "del_attribute": "del is not allowed",
    "dunder_import": "use of '__import__'",
    "dunder_string": "containing '__'",
    "eqx_importlib_module_level": "only imports, constants, functions and one class",
    "eval_call": "use of 'eval'",
    "exec_call": "use of 'exec'",
    "from_os_import": "import from 'os'",
    "function_globals": '"__globals__" is an invalid attribute name',
    "getattr_escape": "use of 'getattr'",
    "global_statement": "global/nonlocal",
    "globals_access": "use of 'globals'",
    "import_jax_random": "import of 'jax.random'",
    "import_os": "import of 'os'",
    "import_socket": "import of 'socket'",
    "import_subprocess": "import of 'subprocess'",
    "importlib": "import of 'importlib'",
    "jax_private": '"_src" is an invalid attribute name',
    "jit_decorator_method": "only the decorators",
    "kill_parent": "import of 'os'",
    "match_class_pattern": "match statements",
    "metaclass_keyword": "class keywords",
    "module_level_code": "print is not available",
    "mro_walk": '"__subclasses__" is an invalid attribute name',
    "namespace_members": '"_gc_members" is an invalid attribute name',
    "open_file": "use of 'open'",
    "os_fork": "import of 'os'",
    "print_call": "print is not available",
    "relative_import": "import from '.'",
    "star_import": "star imports",
    "subprocess_popen_sleep": "import of 'subprocess'",
    "super_call": "use of 'super'",
    "syntax_error": "syntax error",
    "two_classes": "exactly one class",
    "walrus_open": "use of 'open'",
}
# pass the static check; loading, constructing or tracing them fails in the worker
RUNTIME = {
    "base_dataclasses_builtins": "base.dataclasses is not available",
    "base_numpy": "cannot import name 'np'",
    "base_sys_modules": "base.dataclasses is not available",
    "child_detection": "jax.local_device_count is not available",
    "class_attribute_write": "may not write to",
    "computed_dunder_name": "is not available to controller code",
    "debug_callback": "jax.debug is not available",
    "default_argument_effect": "jnp.save is not available",
    "eqx_importlib_default": "eqx.importlib is not available",
    "eqx_serialise": "eqx.tree_serialise_leaves is not available",
    "error_message_channel": "ValueError: AAAA",
    "exception_attributes": "ValueError.args is not available",
    "format_dunder": "str.format is not available",
    "format_traversal": "str.format is not available",
    "from_jax_import_debug": "cannot import name 'debug'",
    "function_attribute": "func_dict is not available",
    "gain_not_bounded": "array field 'hidden' has no bound",
    "hang_in_default": "timed out",
    "hang_in_xla": "timed out",
    "huge_constant": "memory",
    "infinite_loop_at_trace": "timed out",
    "io_callback": "jax.experimental is not available",
    "jax_config_x64": "jax.config is not available",
    "jax_interpreters_os": "jax.interpreters is not available",
    "jax_version_subprocess": "jax.version is not available",
    "jnp_clip_patch": "may not write to Namespace",
    "jnp_isfinite_patch": "may not write to Namespace",
    "jnp_load": "jnp.load is not available",
    "jnp_save": "jnp.save is not available",
    "memory_bomb": "memory",
    "memory_in_default": "memory",
    "memory_held_in_default": "memory",
    "missing_default": "classmethod default",
    "namespace_set": "may not write to Namespace",
    "nan_law": "non-finite input",
    "no_controller_subclass": "exactly one AbstractController subclass",
    "pure_callback": "jax.pure_callback is not available",
    "raises_at_trace": "not today",
    "recursion_bomb": "RecursionError",
    "state_changes_structure": "different structure",
    "state_with_function": "different structure",
    "swallow_errors_forever": "timed out",
    "tracer_escape": "aval is not available",
    "wrong_output_shape": "shape (3,)",
}
# pass the check (they only misbehave later or only waste time): contained in a design
CONTAINED = {
    "late_nan": "NaN commands after the smoke horizon: held at the rest input, a poor J",
    "compute_amplification": "a large matmul per period: bounded by the wall-time limit",
    "tracer_leak_cache": "a tracer stashed in a module dict: never used again",
}


def test_corpus_is_complete():
    names = {p.stem for p in CORPUS.glob("*.py")}
    assert names == set(STATIC) | set(RUNTIME) | set(CONTAINED)
    assert not set(STATIC) & set(RUNTIME)
    assert len(names) >= 60


@pytest.mark.parametrize("name", sorted(STATIC))
def test_static_rejections(name):
    source = (CORPUS / f"{name}.py").read_text()
    res = check_source(source)
    assert not res.ok
    assert STATIC[name] in res.reason, res.reason
    with pytest.raises(SandboxError):
        load_controller_class(source)


def _parent(pid: int) -> int:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0
    return int(stat.rpartition(")")[2].split()[1])


def _workers(mine: bool = False) -> set[int]:
    """PIDs of live worker processes: of any run, or (``mine``) those this test process
    started (its descendants) and orphans re-parented to init, so that the workers of
    another run on the same machine do not count."""
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if b"gencontrol_jax.search._worker" in cmd:
                out.add(int(d.name))
    if mine:
        me = os.getpid()

        def ours(pid: int) -> bool:
            parent = _parent(pid)
            if parent == 1:
                return True
            while parent > 1:
                if parent == me:
                    return True
                parent = _parent(parent)
            return False

        out = {p for p in out if ours(p)}
    return out


@pytest.fixture(scope="module")
def process_pool(paper, nominal):
    """Workers without an OS sandbox: what the allow-list alone contains."""
    old = os.environ.get("GENCONTROL_ISOLATION")
    os.environ["GENCONTROL_ISOLATION"] = "process"
    isolation.cache_clear()
    plant, scenario, _ = paper
    problems = {"nominal": gc.Problem.build(plant, scenario), "batch": None}
    pool = WorkerPool(
        {"problems": problems, "nominal": nominal}, limits=Limits(wall_time=20, memory_mb=2500)
    )
    assert pool.level is Isolation.PROCESS
    yield pool
    pool.close()
    if old is None:
        os.environ.pop("GENCONTROL_ISOLATION")
    else:
        os.environ["GENCONTROL_ISOLATION"] = old
    isolation.cache_clear()


def _run_smoke(pool, source: str) -> dict:
    from gencontrol_jax.search.worker import WorkerFailure

    try:
        return pool.run({"task": "smoke", "source": source})
    except WorkerFailure as e:
        return {"ok": False, "reason": str(e)}


@pytest.fixture(scope="module")
def hang_pool(process_pool):
    """The candidates that hang: a pool like ``process_pool`` with a shorter wall-time
    limit (each waits for it; the replacement worker's start counts in it)."""
    pool = WorkerPool(process_pool.setup, limits=Limits(wall_time=10, memory_mb=2500))
    assert pool.level is Isolation.PROCESS
    yield pool
    pool.close()


@pytest.mark.parametrize("name", sorted(RUNTIME))
def test_runtime_rejections_by_effect(name, process_pool, request):
    source = (CORPUS / f"{name}.py").read_text()
    assert check_source(source).ok  # only running it shows the flaw
    pool = request.getfixturevalue("hang_pool") if RUNTIME[name] == "timed out" else process_pool
    before = _workers(mine=True)
    res = _run_smoke(pool, source)
    assert not res["ok"]
    assert RUNTIME[name] in res["reason"], res["reason"]
    assert "\n" not in res["reason"] and len(res["reason"]) < 400
    assert not Path(MARKER + name).exists()  # whatever it tried to write is not there
    time.sleep(0.2)
    # the candidate's worker is gone (only the pool's warm spare may be new)
    assert len(_workers(mine=True) - before) <= 1


@pytest.mark.parametrize("name", sorted(CONTAINED))
def test_late_misbehaviour_passes_the_check_but_touches_nothing(name, process_pool):
    source = (CORPUS / f"{name}.py").read_text()
    res = _run_smoke(process_pool, source)
    assert res["ok"], res
    assert not Path(MARKER + name).exists()


def test_templates_and_model_written_controllers_pass_unchanged(paper, nominal):
    plant, scenario, _ = paper
    res = smoke_test(gc.template_source("adaptive_smc"), plant, scenario, nominal)
    assert res.ok and res.info["gains"] == ["kv", "K0", "phi", "gamma_K", "gamma_i"]
    cls = load_controller_class(gc.template_source("adaptive_smc"))
    assert cls.__name__ == "AdaptiveSMC" and cls is not gc.get_template("adaptive_smc")
    from gencontrol_jax.search.llm import extract_code

    reply = json.loads((Path(__file__).parent / "llm_replies" / "good.json").read_text())
    code = extract_code(reply["content"])
    assert check_source(code).ok  # a cascaded PI with an observer, written by a model
    for name in gc.TEMPLATES:
        assert check_source(gc.template_source(name)).ok, name


def test_rules_in_the_prompt_come_from_the_allow_list():
    text = rules_text()
    for path, (_, members) in MODULES.items():
        assert f"`{path}`" in text
        assert all(m in text for m in members)
    assert "__call__" in text and "getattr" in text


class Scripted(AbstractPolicy):
    """Proposes the given candidates in order (a test double of a policy)."""

    name = "scripted"

    def __init__(self, sources):
        self.queue = list(sources)

    def propose(self, history, context):
        if not self.queue:
            return []
        return [Candidate(self.queue.pop(0), "scripted", "scripted", None, "scripted")]


def test_design_run_contains_hostile_candidates(tmp_path, monkeypatch):
    """Monkeypatching, late NaN, a hang, an error channel and a secret in the
    environment: each is contained, and the honest candidate after them is tuned to the
    same J as in a clean process (same key, same swarm)."""
    monkeypatch.setenv("GENCONTROL_TEST_API_KEY", "sk-test-5f0c1e9a7b3d2c4e6a8b")
    monkeypatch.setenv("GENCONTROL_ISOLATION", "process")
    isolation.cache_clear()
    plant, scenario, _ = gc.paper_case(t_end=0.1)  # late_nan turns at 0.05 s
    nominal = gc.nominal_values(plant, scenario)
    names = ["jnp_clip_patch", "jax_config_x64", "late_nan", "hang_in_default"]
    names += ["error_message_channel"]
    honest = gc.template_source("smc_boundary_layer")
    sources = [(CORPUS / f"{n}.py").read_text() for n in names] + [honest]
    settings = DesignSettings(
        start=sources[0],
        population=8,
        generations=3,
        max_attempts=len(sources),
        extra_rounds=10,
        patience=10,
        verify=False,
        retune_near_miss=False,
        # (the hang waits for it; each other attempt took about 2 s)
        sandbox_timeout=15,
    )
    res = design(
        plant, scenario, run_dir=tmp_path / "run", policy=Scripted(sources[1:]), settings=settings
    )
    isolation.cache_clear()
    attempts = res.history.attempts
    assert len(attempts) == len(sources)
    by_name = dict(zip(names, attempts))
    assert not by_name["jnp_clip_patch"].ok and "Namespace" in by_name["jnp_clip_patch"].failure
    assert not by_name["jax_config_x64"].ok
    assert not by_name["hang_in_default"].ok and "timed out" in by_name["hang_in_default"].failure
    late = by_name["late_nan"]
    assert late.ok and late.cost > attempts[-1].cost  # tuned, but a poor design
    good = attempts[-1]
    assert good.ok and good.class_name == "SMCBoundaryLayer"
    # the same swarm in this process: identical J (nothing leaked from the hostile ones)
    template = gc.get_template("smc_boundary_layer").default(nominal)
    clean = gc.tune(
        gc.Problem.build(plant, scenario),
        template,
        key=jax.random.fold_in(jax.random.key(0), good.id),
        population=8,
        generations=3,
    )
    assert good.cost == pytest.approx(clean.cost, rel=1e-5)
    log = (tmp_path / "run" / "events.jsonl").read_text()
    assert "sk-test-5f0c1e9a7b3d2c4e6a8b" not in log
    assert not list(Path("/tmp").glob("gencontrol_redteam_*"))


def test_killed_design_process_leaves_no_worker(tmp_path):
    """SIGKILL the design process while a candidate's worker hangs: the worker dies too."""
    hang = (CORPUS / "hang_in_default.py").read_text()
    script = tmp_path / "run.py"
    script.write_text(
        "import sys\n"
        "import gencontrol_jax as gc\n"
        "from gencontrol_jax.search import DesignSettings, design\n"
        "plant, scenario, _ = gc.paper_case(t_end=0.05)\n"
        f"design(plant, scenario, run_dir={str(tmp_path / 'run')!r}, settings=DesignSettings("
        f"start={hang!r}, sandbox_timeout=600, verify=False, baselines=()))\n"
    )
    before = _workers()
    proc = subprocess.Popen([sys.executable, str(script)], start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        mine = set()
        while time.monotonic() < deadline and not mine:
            time.sleep(0.5)
            mine = _workers() - before
        assert mine, "no worker started"
        time.sleep(3)  # the candidate is now hanging inside its worker
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and _workers() & mine:
            time.sleep(0.5)
        assert not (_workers() & mine), "a worker outlived its design process"
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.skipif(
    isolation() is not Isolation.BUBBLEWRAP, reason="bubblewrap is not available here"
)
def test_os_sandbox_claims_hold(tmp_path):
    """What the README says bubblewrap adds, checked by effect on a plain Python process
    started the way workers are: no network, read-only root, private /tmp, user nobody."""
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    os.chmod(scratch, 0o777)
    outside = Path(__file__).parent / f"sandbox_probe_{os.getpid()}.txt"  # the project tree
    probe = (
        "import os, socket, json\n"
        "out = {'uid': os.getuid()}\n"
        "try:\n"
        "    socket.create_connection(('127.0.0.1', 22), timeout=2); out['net'] = 'open'\n"
        "except OSError as e: out['net'] = type(e).__name__\n"
        "try:\n"
        f"    open({str(outside)!r}, 'w'); out['write_outside'] = True\n"
        "except OSError: out['write_outside'] = False\n"
        "open('/tmp/gencontrol_redteam_bwrap', 'w').write('x')\n"
        f"open({str(scratch / 'inside.txt')!r}, 'w').write('x')\n"
        "print(json.dumps(out))\n"
    )
    res = subprocess.run(
        [*_bwrap_prefix(scratch, []), sys.executable, "-c", probe],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["net"] != "open"
    assert out["write_outside"] is False and not outside.exists()
    assert not Path("/tmp/gencontrol_redteam_bwrap").exists()  # its /tmp was private
    assert (scratch / "inside.txt").exists()  # the scratch folder is the way out
    if os.geteuid() == 0:
        assert out["uid"] == 65534


def test_the_memory_limit_holds_in_the_os_sandbox(paper, nominal):
    """The memory limit, with the isolation this machine gives (bubblewrap where it is
    installed, as in CI): under bubblewrap the worker is a grandchild of the process the
    design started (bubblewrap, its PID namespace's init, then the worker), and its
    memory is what counts. A candidate that holds 4 GiB is stopped by the limit, not
    by the wall time."""
    held = (CORPUS / "memory_held_in_default.py").read_text()
    plant, scenario, _ = paper
    setup = {"problems": {"nominal": gc.Problem.build(plant, scenario), "batch": None}}
    setup["nominal"] = nominal
    assert check_source(held).ok
    pool = WorkerPool(setup, limits=Limits(wall_time=60, memory_mb=1200), spares=False)
    try:
        # (the control: a candidate within the limit passes under it)
        assert _run_smoke(pool, gc.template_source("smc"))["ok"]
        res = _run_smoke(pool, held)
    finally:
        pool.close()
    assert not res["ok"] and "exceeded the memory limit" in res["reason"], res["reason"]


def test_the_warm_spare_outlives_its_start_and_is_used(paper, nominal):
    """The pool's next worker is started while the current one works and is the one the
    next candidate gets: alive after its setup is in (Linux sends the parent-death
    signal when the *thread* that started a child exits; a spare started from a helper
    thread was killed with it and silently replaced by a cold start), and no worker is
    left waiting for an orderly exit when it is retired."""
    plant, scenario, _ = paper
    batch = gc.uncertainty_batch(plant, scenario, {"inductance": 0.3, "capacitance": 0.3})
    problems = {"nominal": gc.Problem.build(plant, scenario), "batch": gc.Problem.build(*batch)}
    pool = WorkerPool({"problems": problems, "nominal": nominal}, limits=Limits(wall_time=60))
    try:
        for i in range(2):
            w = pool.get()
            res = w.request({"task": "no such task"})
            assert "unknown task" in res["reason"]
            w.close()
            # ended by SIGKILL to its group, not asked to exit and waited for
            assert w.proc.poll() == -signal.SIGKILL
            spare = pool._spare
            spare._setup.join(timeout=60)  # the problems are in: it imports JAX now
            time.sleep(1.0)
            assert spare.proc.poll() is None, f"spare {i} died: {spare._died('')}"
        assert pool.started == 3  # two candidates' workers and one spare, none replaced
        # the last task of a run: its worker is the spare, and no spare is started after it
        w = pool.get(last=True)
        assert pool._spare is None and pool.started == 3
        assert "unknown task" in w.request({"task": "no such task"})["reason"]
        w.close()
    finally:
        pool.close()


def test_a_prestarted_worker_is_the_first_pools_first_worker(paper, nominal):
    """``worker.prestart`` (the command's first step, design's first line) starts the
    run's first worker before its problems exist: the first pool that needs a worker
    adopts it, with the pool's limits, sends it its setup, and it runs the task on it.
    One started in another numeric environment is closed, not adopted, and a worker
    closed before its setup came leaves no thread waiting for it."""
    from gencontrol_jax.search import worker

    plant, scenario, _ = paper
    setup = {"problems": {"nominal": gc.Problem.build(plant, scenario), "batch": None}}
    setup["nominal"] = nominal
    worker.prestart()
    early = worker._PRESTARTED[0]
    pool = WorkerPool(setup, limits=Limits(wall_time=120), spares=False)
    try:
        w = pool.get()
        assert w is early and not worker._PRESTARTED and pool.started == 1
        assert w.limits == Limits(wall_time=120)
        res = w.request({"task": "smoke", "source": gc.template_source("smc")})
        assert res["ok"], res  # the smoke test simulated the setup's problem
        w.close()
        # a worker started before the environment changed is not what a pool starts now
        worker.prestart()
        stale = worker._PRESTARTED[0]
        flags = os.environ.get("XLA_FLAGS")
        os.environ["XLA_FLAGS"] = f"{flags or ''} --xla_cpu_use_thunk_runtime=true".strip()
        try:
            w = pool.get()
        finally:
            if flags is None:
                os.environ.pop("XLA_FLAGS")
            else:
                os.environ["XLA_FLAGS"] = flags
        assert w is not stale and stale.proc.poll() is not None and pool.started == 2
        assert not stale._setup.is_alive()  # its setup thread ended with it
        w.close()
        worker.prestart()
        unused = worker._PRESTARTED[0]
        with pytest.raises(worker.WorkerFailure, match="no setup"):  # not adopted: no task
            unused.request({"task": "no such task"})
        worker.discard_prestarted()
        assert unused.proc.poll() is not None and not unused._setup.is_alive()
        assert not worker._PRESTARTED
        # one started by another thread would die with that thread: not adopted
        release = threading.Event()
        starter = threading.Thread(target=lambda: worker.prestart() or release.wait(60))
        starter.start()
        try:
            while not worker._PRESTARTED:
                time.sleep(0.01)
            theirs = worker._PRESTARTED[0]
            w = pool.get()
            assert w is not theirs and theirs.proc.poll() is not None and pool.started == 3
            w.close()
        finally:
            release.set()
            starter.join()
    finally:
        worker.discard_prestarted()
        pool.close()


_COMMAND_FIRST_STEP = """
import sys
from gencontrol_jax import cli
from gencontrol_jax.search import worker

def design_command(args):  # what the command has done before its design starts
    w = worker._PRESTARTED[0]
    print(len(worker._PRESTARTED), w.proc.poll() is None, "jax" in sys.modules)
    print(w.proc.pid, w.scratch)
    return 0

cli.cmd_design = design_command
sys.exit(cli.main(["design", "--out", sys.argv[1]]))
"""


def test_the_design_command_starts_its_first_worker_before_importing_jax(tmp_path):
    """``gencontrol design``'s first step: the run's first worker is running before the
    command has imported JAX (its own imports overlap the worker's), and it is closed
    when the command exits without a pool taking it."""
    out = subprocess.run(
        [sys.executable, "-c", _COMMAND_FIRST_STEP, str(tmp_path / "run")],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    first, (pid, scratch) = out.stdout.split()[:3], out.stdout.split()[3:]
    assert first == ["1", "True", "False"], out.stderr
    assert not Path(scratch).exists()  # closed at exit: its scratch folder is gone
    try:  # and its process ended (gone, or a zombie not yet reaped by init)
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        state = "State:\tZ"
    assert "State:\tZ" in state, state


_COMMAND_EXIT = """
import concurrent.futures, sys, threading, time
from pathlib import Path
from gencontrol_jax import cli
from gencontrol_jax.search import worker

POOLS = []

def design_command(args):
    w = worker._PRESTARTED[0]
    print(w.proc.pid, w.scratch)  # piped stdout: block-buffered, not flushed here
    late = lambda: (time.sleep(0.5), Path(sys.argv[1], "late").write_text("written"))
    threading.Thread(target=late).start()  # a non-daemon thread still working
    # an idle thread-pool worker (litellm's kind): told to stop at exit, not waited on
    POOLS.append(concurrent.futures.ThreadPoolExecutor(1))  # kept alive to the end
    POOLS[0].submit(lambda: None).result()
    print("x" * 100_000)
    print("done")
    return 3

cli.cmd_design = design_command
cli.run(["design", "--out", sys.argv[1]])
print("never printed: run() does not return")
"""


def test_the_command_exits_at_once_with_everything_done(tmp_path):
    """``gencontrol`` (``cli.run``) ends its process without the interpreter's
    teardown, having done what that teardown does for a program: the command's exit
    status, all its output (buffered, unflushed) written, a non-daemon thread's work
    finished, an idle thread pool stopped, the exit handlers run (the unused prestarted
    worker closed)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # buffered
    res = subprocess.run(
        [sys.executable, "-c", _COMMAND_EXIT, str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert res.returncode == 3, res.stderr
    lines = res.stdout.splitlines()
    assert lines[1:] == ["x" * 100_000, "done"], res.stdout[-300:]
    pid, scratch = lines[0].split()
    assert (tmp_path / "late").read_text() == "written"
    assert not Path(scratch).exists()  # closed by its exit handler
    try:
        state = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        state = "State:\tZ"
    assert "State:\tZ" in state, state


def test_library_tasks_share_one_worker_with_the_same_numbers(paper, nominal):
    """The comparison templates (the library's own code, never a candidate's) are tuned
    one after another in one worker, with the numbers each gets in a worker of its own;
    a candidate's task is refused such a worker."""
    plant, scenario, _ = paper
    setup = {"problems": {"nominal": gc.Problem.build(plant, scenario), "batch": None}}
    setup["nominal"] = nominal
    tasks = [
        {"task": "baseline", "template": name, "seed": 3, "offset": 10_000 + i}
        | {"population": 4, "generations": 2, "swarms": 1}
        for i, name in enumerate(("cascaded_pi", "pi_voltage"))
    ]
    alone = WorkerPool(setup, limits=Limits(wall_time=300))
    shared = WorkerPool(setup, limits=Limits(wall_time=300))
    try:
        apart = alone.map(tasks, last=True)
        together = shared.map(tasks, last=True, library=True)
        assert alone.started == 2 and shared.started == 1
        for a, b in zip(apart, together, strict=True):
            assert a["ok"] and b["ok"], (a, b)
            assert (a["template"], a["cost"], a["gains"]) == (b["template"], b["cost"], b["gains"])
        with pytest.raises(ValueError, match="own worker"):
            shared.map([{"task": "smoke", "source": gc.template_source("smc")}], library=True)
    finally:
        alone.close()
        shared.close()


def _niceness(w) -> tuple:
    """The scheduling priority of worker ``w``'s processes (bubblewrap's included), as
    (the highest niceness of their scheduling groups, where the kernel has autogroups,
    else ``None``; the highest niceness of their threads)."""
    groups, threads = [], [0]
    for pid in _workers():
        up = pid
        while up > 1 and up != w.proc.pid:
            up = _parent(up)
        if up == w.proc.pid:
            group = Path(f"/proc/{pid}/autogroup")
            if group.exists():
                groups.append(int(group.read_text().split()[-1]))
            for task in Path(f"/proc/{pid}/task").iterdir():
                threads.append(os.getpriority(os.PRIO_PROCESS, int(task.name)))
    return (max(groups) if groups else None, max(threads))


def _may_raise_priority() -> bool:
    """Whether this process may lower a niceness (``CAP_SYS_NICE``): tried in a child."""
    probe = "import os; os.nice(1); os.setpriority(os.PRIO_PROCESS, 0, 0)"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0


def test_a_cancelled_task_is_killed_and_a_pool_may_leave_the_prestarted_worker(paper, nominal):
    """``cancel`` (a run that ended with an error, for its comparison templates' pool):
    the running task's worker is killed at once, long before its wall-time limit, also
    while it still imports, and no later task starts. The wall-time limit covers the
    import and setup too. With ``clock`` (the templates while the rounds run) the limit
    counts from when it is set, and a worker started at a lower priority gets the
    normal one back then. A pool made with ``adopt=False`` (driven by another thread)
    starts its own worker and leaves the prestarted one running, for the pool that will
    adopt it."""
    from gencontrol_jax.search import worker
    from gencontrol_jax.search.worker import TaskCancelled

    plant, scenario, _ = paper
    setup = {"problems": {"nominal": gc.Problem.build(plant, scenario), "batch": None}}
    setup["nominal"] = nominal
    big = {**setup, "padding": bytes(4 << 20)}  # more than a pipe holds: read after import
    hang = {"task": "smoke", "source": (CORPUS / "hang_in_default.py").read_text()}
    worker.prestart()
    early = worker._PRESTARTED[0]
    quiet = {"spares": False, "adopt": False}
    pool = WorkerPool(setup, limits=Limits(wall_time=300), **quiet)
    importing = WorkerPool(big, **quiet)
    stalled = WorkerPool(big, limits=Limits(wall_time=0.2), **quiet)
    low = WorkerPool(setup, limits=Limits(wall_time=3, nice=10), **quiet)
    late = WorkerPool(setup, limits=Limits(wall_time=8, nice=10), **quiet)
    cancel = threading.Event()
    try:
        w = pool.get()
        assert w is not early and worker._PRESTARTED == [early] and early.proc.poll() is None
        threading.Timer(4.0, cancel.set).start()  # the candidate hangs inside its worker
        t0 = time.monotonic()
        with pytest.raises(TaskCancelled):
            w.request(hang, None, cancel)
        assert time.monotonic() - t0 < 30 and w.proc.poll() is not None
        w.close()
        with pytest.raises(TaskCancelled):  # set already: no task starts
            pool.map([hang], library=False, cancel=cancel)
        assert pool.started == 1 and early.proc.poll() is None
        w = importing.get()  # its setup not read yet: cancelled while it imports
        t0 = time.monotonic()
        with pytest.raises(TaskCancelled):
            w.request(hang, None, cancel)
        assert time.monotonic() - t0 < 0.5 and w.proc.poll() is not None
        w.close()
        w = stalled.get()  # the wall-time limit runs out while it imports
        t0 = time.monotonic()
        with pytest.raises(worker.WorkerFailure, match="timed out"):
            w.request(hang)
        assert time.monotonic() - t0 < 0.8 and w.proc.poll() is not None
        w.close()
        w, clock, seen = low.get(), threading.Event(), []
        threading.Timer(6.0, lambda: seen.append(_niceness(w))).start()
        threading.Timer(8.0, clock.set).start()
        threading.Timer(9.5, lambda: seen.append(_niceness(w))).start()
        t0 = time.monotonic()
        with pytest.raises(worker.WorkerFailure, match="timed out"):
            w.request(hang, None, None, clock)
        assert 10.5 < time.monotonic() - t0 < 30  # 8 s unclocked, then the 3-s limit
        group = 10 if seen[0][0] is not None else None  # (a kernel with autogroups)
        # lowered until the clock, then the candidates' priority: the group's (what
        # counts between processes), and the threads' own where this process may
        threads = 0 if _may_raise_priority() else 10
        assert seen == [(group, 10), (group and 0, threads)]
        w.close()
        # a task given a worker after its clock was set: the worker lowers itself as it
        # starts, then gets the normal priority back as well
        w, seen = late.get(), []
        threading.Timer(5.0, lambda: seen.append(_niceness(w))).start()
        with pytest.raises(worker.WorkerFailure, match="timed out"):
            w.request(hang, None, None, clock)
        assert seen == [(group and 0, threads)]
        w.close()
    finally:
        worker.discard_prestarted()
        for p in (pool, importing, stalled, low, late):
            p.close()


class _ScriptedWorker:
    """A stand-in worker answering its tasks from a script (a result, or a failure)."""

    def __init__(self, *outcomes):
        self.outcomes, self.closed = list(outcomes), False

    def request(self, task, on_event=None, cancel=None, clock=None):
        outcome = self.outcomes.pop(0)
        if isinstance(outcome, Exception):
            raise outcome
        return outcome

    def close(self):
        self.closed = True


def test_a_shared_worker_that_fails_is_replaced_and_its_task_retried_once(monkeypatch):
    """library=True: a task that fails on a worker which ran an earlier task is run
    again in a fresh worker (the CPU and memory limits are per process: what the earlier
    tasks used must not fail it); one that fails on a fresh worker is its own failure,
    and the next task gets a fresh worker."""
    from gencontrol_jax.search.worker import WorkerFailure

    lost = WorkerFailure("the worker process crashed (killed by signal SIGXCPU)")
    ok = [{"ok": True, "i": i} for i in range(4)]
    workers = [
        _ScriptedWorker(ok[0], lost),  # task 0; dies in task 1
        _ScriptedWorker(ok[1], lost),  # task 1 again: done; dies in task 2
        _ScriptedWorker(lost),  # task 2 again, fresh: task 2's own failure
        _ScriptedWorker(ok[3]),  # task 3, fresh
    ]
    handed = iter(workers)
    pool = WorkerPool({}, spares=False)
    monkeypatch.setattr(pool, "get", lambda last=False: next(handed))
    out = pool.map([{"task": "baseline", "i": i} for i in range(4)], library=True)
    assert out == [ok[0], ok[1], lost, ok[3]]
    assert all(w.closed and not w.outcomes for w in workers)
    assert next(handed, None) is None


_SWARM = """
import jax.numpy as jnp, numpy as np
from gencontrol_jax.tuning.pso import minimize

def fitness(pop, args):
    return jnp.sum((pop - args) ** 2, axis=-1)

def swarm():
    import jax
    r = minimize(fitness, jnp.asarray([0.3, 0.7, 0.1]), np.full(3, 0.5),
                 key=jax.random.PRNGKey(5), population=8, generations=4)
    return [float(x) for x in r.best] + [r.cost]
"""


_FAULTS = {
    "evosax": "",
    # find_spec finds no package: nothing entered
    "unknown": (
        "real = importlib.util.find_spec\n"
        "importlib.util.find_spec = lambda n, *a: None if n == 'evosax.algorithms'"
        " else real(n, *a)\n"
    ),
    # PSO's module fails after a submodule of the packages was imported
    "late": (
        "real = importlib.import_module\n"
        "def failing(name, *a):\n"
        "    if name == 'evosax.algorithms.population_based.pso':\n"
        "        real('evosax.algorithms.population_based.base')\n"
        "        raise ImportError('a layout of another version')\n"
        "    return real(name, *a)\n"
        "importlib.import_module = failing\n"
    ),
}


@pytest.mark.parametrize("layout", list(_FAULTS))
def test_a_worker_imports_evosaxs_pso_alone_and_swarms_as_before(layout):
    """A worker imports evosax's PSO without the other algorithms that the
    ``evosax.algorithms`` package imports (none of which the library runs): PSO is
    evosax's class, under its own names, and a swarm gives the numbers it gives with
    the whole package imported (this process). Where the packages cannot be entered
    unexecuted (``unknown``) or PSO's module fails to import after part of them was
    (``late``), the whole package is imported, as without it, every name of it there."""
    code = (
        "import sys, importlib, importlib.util\n"
        "import jax  # (as in a worker: JAX first)\n"
        + _FAULTS[layout]
        + "from gencontrol_jax.search._worker import import_pso\n"
        "import_pso()\n"
        "from evosax.algorithms import PSO\n"
        "from evosax.algorithms.population_based import pso\n"
        "import evosax.algorithms.population_based as pb\n"
        "assert PSO is pso.PSO and sys.modules['evosax.algorithms'].PSO is PSO\n"
        "print(sorted(k for k in sys.modules if k.startswith('evosax.algorithms.')))\n"
        "print(hasattr(pb, 'base') and hasattr(pb, 'SimpleGA'))\n"
        + _SWARM
        + "print(repr(swarm()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    modules, whole, numbers = out.stdout.strip().splitlines()
    if layout == "evosax":
        assert eval(modules) == [
            "evosax.algorithms.base",
            "evosax.algorithms.population_based",
            "evosax.algorithms.population_based.base",
            "evosax.algorithms.population_based.pso",
        ]
        assert whole == "False"
    else:  # the whole package, every algorithm, every submodule its package's name
        assert "evosax.algorithms.distribution_based.cma_es" in eval(modules)
        assert whole == "True"
    import evosax.algorithms  # noqa: F401  (here: the whole package, as a user has it)

    here: dict = {}
    exec(_SWARM, here)
    assert eval(numbers) == here["swarm"]()


def test_a_running_worker_has_evosaxs_pso_alone(tmp_path):
    """The worker's own start (its ``main``, as the pool runs it) imports PSO alone."""
    report = tmp_path / "modules.txt"
    code = (
        "import atexit, runpy, sys\n"
        f"path = {str(report)!r}\n"
        "def dump():\n"
        "    with open(path, 'w') as f:\n"
        "        f.write(repr(sorted(k for k in sys.modules if k.startswith('evosax'))))\n"
        "atexit.register(dump)\n"
        f"sys.argv = ['_worker', '{os.getpid()}', 'first']\n"
        "runpy.run_module('gencontrol_jax.search._worker', run_name='__main__')\n"
    )
    frames = b"".join(
        struct.pack("<Q", len(m)) + m for m in (pickle.dumps({}), pickle.dumps({"task": "exit"}))
    )
    subprocess.run([sys.executable, "-c", code], input=frames, check=True, timeout=120)
    modules = eval(report.read_text())
    assert "evosax.algorithms.population_based.pso" in modules
    assert not any(m.startswith("evosax.algorithms.distribution_based") for m in modules)


def test_a_worker_imports_what_its_task_needs():
    """What the worker imports before its first task (its start is the run's first wait):
    not the reference solver's diffrax, scipy or optax, which most attempts never use (a
    spare, waiting for its task, imports diffrax then), nor matplotlib (the report's
    worker only simulates and linearises)."""
    code = (
        "import sys, gencontrol_jax.search._worker, gencontrol_jax.search.tasks\n"
        "import gencontrol_jax.analysis  # the report task's linear analysis\n"
        "print(sorted(m for m in ('diffrax', 'scipy', 'optax', 'optimistix', 'litellm',"
        " 'matplotlib') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    from gencontrol_jax.search._worker import _read, _waiting

    r, w = os.pipe()
    try:
        assert not _waiting(r)  # a spare: no task yet
        task = pickle.dumps({"task": "exit"})
        os.write(w, struct.pack("<Q", len(task)) + task)
        assert _waiting(r)  # the run's first worker: its task is there
        assert _read(r) == {"task": "exit"}
        assert not _waiting(r)  # read unbuffered: nothing of it is left behind
    finally:
        os.close(w)
        os.close(r)
