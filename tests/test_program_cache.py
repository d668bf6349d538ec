"""The program cache (gencontrol_jax._program_cache): a stored program gives what a
trace gives, is found without tracing, and only by what determines it."""

import dataclasses
import time

import equinox as eqx
import jax
import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax import _program_cache as pc
from gencontrol_jax.scenario import stack, truncated
from gencontrol_jax.search.restricted import load_controller_class
from gencontrol_jax.tuning import Problem, evaluate, tune

SMC = gc.template_source("smc")
# the same class name and fields, another law: only the source tells them apart
SMC_DOUBLE = SMC.replace("- self.K * jnp.sign(s)", "- 2.0 * self.K * jnp.sign(s)")


@pytest.fixture(scope="module")
def problem(paper):
    plant, scenario, objective = paper
    return Problem.build(plant, truncated(scenario, 1500), objective)


@pytest.fixture
def cache(tmp_path):
    pc.enable(tmp_path / "programs")
    pc.forget()
    yield tmp_path / "programs"
    pc.enable(None)
    pc.forget()


def _traces(fn_name: str):
    """A list that gets one entry per trace of ``fn_name`` while registered."""
    seen = []

    def listener(name, duration, **kw):
        if name.endswith("jaxpr_trace_duration") and kw.get("fun_name") == fn_name:
            seen.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    return seen, listener


def _unregister(listener):
    from jax._src import monitoring

    monitoring.unregister_event_duration_listener(listener)


def _same(a, b):
    assert a.cost == b.cost
    for x, y in zip(jax.tree.leaves(a.metrics), jax.tree.leaves(b.metrics)):
        np.testing.assert_array_equal(x, y)


def test_a_stored_program_is_loaded_without_a_trace_and_gives_the_same_numbers(
    problem, nominal, cache
):
    ctrl = load_controller_class(SMC).default(nominal)
    pc.enable(None)
    plain = evaluate(problem, ctrl)  # eqx.filter_jit, as without the cache
    pc.enable(cache)
    before = dict(pc.stats)
    built = evaluate(problem, ctrl)
    assert pc.counts_since(before) == {"loaded": 0, "compiled": 1, "uncached": 0}
    assert len(list(cache.glob("*.program"))) == 1
    pc.forget()  # as a new worker: nothing in memory, the folder as it is
    seen, listener = _traces("_evaluate")
    try:
        loaded = evaluate(problem, ctrl)
    finally:
        _unregister(listener)
    assert seen == []
    assert pc.counts_since(before) == {"loaded": 1, "compiled": 1, "uncached": 0}
    _same(plain, built)
    _same(plain, loaded)
    # other gains are inputs of the same program
    other = evaluate(problem, eqx.tree_at(lambda c: c.K, ctrl, ctrl.K * 4.0))
    assert pc.counts_since(before)["compiled"] == 1 and other.cost != plain.cost


def test_a_candidate_is_keyed_by_its_source(problem, nominal, cache):
    """Two candidates with one class name and the same fields but different laws: each
    gets its own program (a key by name alone would give the second the first's J)."""
    a = load_controller_class(SMC).default(nominal)
    b = load_controller_class(SMC_DOUBLE).default(nominal)
    assert type(a).__name__ == type(b).__name__
    ev_a, ev_b = evaluate(problem, a), evaluate(problem, b)
    pc.forget()
    again_b = evaluate(problem, b)
    pc.enable(None)
    plain_b = evaluate(problem, b)
    assert ev_a.cost != ev_b.cost
    _same(ev_b, plain_b)
    _same(again_b, plain_b)
    assert len(list(cache.glob("*.program"))) == 2


def test_what_determines_a_program_is_in_its_key(problem, nominal, cache, monkeypatch):
    ctrl = gc.get_template("smc").default(nominal)
    evaluate(problem, ctrl)
    n = 1
    # a shape, a static field, the library's code, the environment: new programs
    plant, scenario = problem.member(0)
    batch = Problem.build(stack([plant, plant]), stack([scenario, scenario]), problem.objective)
    evaluate(batch, ctrl)
    n += 1
    evaluate(problem, dataclasses.replace(ctrl, i_max=5.0))
    n += 1
    monkeypatch.setattr(pc, "library_fingerprint", lambda: "another version")
    evaluate(problem, ctrl)
    n += 1
    monkeypatch.setenv("GENCONTROL_LOOP_KERNELS", "0")
    evaluate(problem, ctrl)
    n += 1
    assert len(list(cache.glob("*.program"))) == n


def test_an_argument_without_a_fingerprint_is_not_cached(problem, nominal, cache):
    """A controller class from outside the library (this test module: its code is in no
    fingerprint) goes to eqx.filter_jit, with the right numbers."""

    class Scaled(type(gc.get_template("smc").default(nominal))):
        def __call__(self, meas, ref, state, dt):
            u, state = super().__call__(meas, ref, state, dt)
            return 0.9 * u, state

    base = gc.get_template("smc").default(nominal)
    ctrl = Scaled(kv=base.kv, K=base.K, r_nom=base.r_nom, i_max=base.i_max)
    before = dict(pc.stats)
    got = evaluate(problem, ctrl)
    assert pc.counts_since(before) == {"loaded": 0, "compiled": 0, "uncached": 1}
    assert "test_program_cache" in pc.stats["why"]
    assert list(cache.glob("*.program")) == []
    pc.enable(None)
    _same(got, evaluate(problem, ctrl))


def test_a_damaged_program_file_is_compiled_again(problem, nominal, cache):
    ctrl = gc.get_template("smc").default(nominal)
    first = evaluate(problem, ctrl)
    (path,) = cache.glob("*.program")
    path.write_bytes(b"not a program")
    pc.forget()
    before = dict(pc.stats)
    _same(first, evaluate(problem, ctrl))
    assert pc.counts_since(before)["compiled"] == 1
    assert path.read_bytes() != b"not a program"


def test_a_swarm_from_stored_programs_is_the_traced_swarm(problem, nominal, cache):
    """PSO (its placeholder and chunk programs, the strategy a static argument holding
    arrays) from stored programs: the same best gains and history."""
    ctrl = gc.get_template("smc").default(nominal)
    kw = dict(key=jax.random.key(3), population=8, generations=4, chunk=2)
    pc.enable(None)
    plain = tune(problem, ctrl, **kw)
    pc.enable(cache)
    built = tune(problem, ctrl, **kw)
    pc.forget()
    before = dict(pc.stats)
    loaded = tune(problem, ctrl, **kw)
    counts = pc.counts_since(before)
    assert counts["compiled"] == 0 and counts["loaded"] >= 2 and counts["uncached"] == 0
    for r in (built, loaded):
        assert r.cost == plain.cost
        np.testing.assert_array_equal(r.unit_point, plain.unit_point)
        np.testing.assert_array_equal(r.best_history, plain.best_history)


@pytest.fixture
def persistent_cache(tmp_path):
    """JAX's persistent compilation cache in a folder of its own (as the workers have)."""
    from jax._src import compilation_cache

    saved = {
        k: jax.config.values[k]
        for k in (
            "jax_compilation_cache_dir",
            "jax_persistent_cache_min_compile_time_secs",
            "jax_persistent_cache_min_entry_size_bytes",
        )
    }
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    compilation_cache.reset_cache()
    yield tmp_path / "xla"
    for k, v in saved.items():
        jax.config.update(k, v)
    compilation_cache.reset_cache()


def test_a_program_in_the_compilation_cache_is_compiled_before_it_is_stored(
    nominal, persistent_cache, cache
):
    """A program JAX's persistent cache already holds (here: stored once, then its file
    removed, as after a library update that left the program itself unchanged): the
    executable XLA:CPU loads from there serialises without some of its kernels, so the
    program cache compiles its own copy; the stored program then runs in a fresh
    process's place ("Function ... not found" otherwise)."""
    from gencontrol_jax.tuning import pso
    from gencontrol_jax.tuning.space import ParameterSpace

    ctrl = gc.get_template("smc").default(nominal)
    space = ParameterSpace.of(ctrl)
    args = (space, (ctrl, ctrl))
    first = pso._encode(*args)  # compiled: into the persistent cache too
    for f in cache.glob("*.program"):
        f.unlink()
    pc.forget()
    pso._encode(*args)  # compiled again: the persistent cache has it
    pc.forget()
    before = dict(pc.stats)
    loaded = pso._encode(*args)
    assert pc.stats["broken"] == before["broken"]
    assert pc.counts_since(before) == {"loaded": 1, "compiled": 0, "uncached": 0}
    np.testing.assert_array_equal(first, loaded)


def _digest(obj) -> str:
    fp = pc._Fingerprint()
    fp.value(obj)
    return fp.h.hexdigest()


def test_static_values_that_differ_fingerprint_apart():
    """Values a program can depend on that a repr would merge (helper-found cases)."""
    from gencontrol_jax.scenario import SegmentKind

    assert _digest(0.0) != _digest(-0.0)
    assert _digest(float("nan")) != _digest(-float("nan"))
    assert _digest(1) != _digest(True) != _digest(1.0)
    assert _digest((1, 2)) != _digest([1, 2])
    assert _digest({"a": 1, "b": 2}) != _digest({"b": 2, "a": 1})  # iteration order
    kinds = list(SegmentKind)[:2]
    assert _digest(frozenset(kinds)) == _digest(frozenset(reversed(kinds)))
    # two local functions of one line (a library module's): told apart by their code
    f, g = (lambda x: x + 1.0), (lambda x: x * 10.0)
    for h in (f, g):
        h.__module__ = "gencontrol_jax.scenario"
    assert _digest(f) != _digest(g)

    # from outside the library, in a set, or behind a wrapper: no fingerprint
    class Local:
        pass

    for unkeyable in (Local, frozenset({Local()}), jax.custom_jvp(lambda x: x)):
        with pytest.raises(pc.Unkeyable):
            _digest(unkeyable)


def test_code_edited_after_import_is_neither_stored_nor_loaded(
    problem, nominal, cache, monkeypatch
):
    """A process whose library files changed after it imported them runs the old code:
    its programs are not stored under the files' key, nor stored ones loaded."""
    ctrl = gc.get_template("smc").default(nominal)
    first = evaluate(problem, ctrl)
    pc.forget()
    monkeypatch.setattr(pc, "_IMPORTED_SOURCES", ())  # as if every file had changed
    before = dict(pc.stats)
    again = evaluate(problem, ctrl)
    assert pc.counts_since(before) == {"loaded": 0, "compiled": 1, "uncached": 0}
    assert pc.stats["unstored"] == before["unstored"] + 1
    _same(first, again)


def test_a_cached_function_inside_another_transformation_is_traced_into_it(nominal, cache):
    from gencontrol_jax.tuning import pso
    from gencontrol_jax.tuning.space import ParameterSpace

    ctrl = gc.get_template("smc").default(nominal)
    space = ParameterSpace.of(ctrl)
    direct = pso._encode(space, (ctrl,))
    inside = jax.jit(lambda c: pso._encode(space, (c,)))(ctrl)
    np.testing.assert_array_equal(direct, inside)


def test_a_repeated_call_is_keyed_once(problem, nominal, cache, monkeypatch):
    """A swarm repeats one call (its chunks): the arguments are fingerprinted for the
    first only; a change of what the key holds is fingerprinted again."""
    keyed = []
    real = pc._key
    monkeypatch.setattr(pc, "_key", lambda *a: keyed.append(a[0].__name__) or real(*a))
    ctrl = gc.get_template("smc").default(nominal)
    runs = [evaluate(problem, eqx.tree_at(lambda c: c.K, ctrl, ctrl.K * s)) for s in (1, 2, 3)]
    assert keyed == ["_evaluate"]
    assert len({r.cost for r in runs}) == 3  # the gains are the program's inputs
    evaluate(problem, dataclasses.replace(ctrl, i_max=5.0))  # a static field
    monkeypatch.setenv("GENCONTROL_LOOP_KERNELS", "0")  # the environment
    evaluate(problem, ctrl)
    assert keyed == ["_evaluate"] * 3
    assert len(list(cache.glob("*.program"))) == 3
    # a memo hit is trusted only for a program this process holds (one whose build
    # failed, or one dropped: its call is fingerprinted again)
    from gencontrol_jax.tuning import problem as problem_module

    problem_module._evaluate._loaded.clear()
    evaluate(problem, ctrl)
    assert keyed == ["_evaluate"] * 4


def test_the_memo_tells_apart_static_leaves_python_calls_equal():
    """0.0 and -0.0, 1, 1.0 and True are equal in Python and may trace apart."""
    tree = jax.tree.structure(())

    def memo(*static):
        return pc._memo_key(static, [], tree)

    assert memo(0.0) != memo(-0.0)
    assert memo(1) != memo(1.0) != memo(True) != memo(1)
    assert memo(2.5) == memo(2.5)
    with pytest.raises(TypeError):  # no memo for an unhashable part: _key decides
        memo({1.0})  # (a set is a leaf; a list would be a node)


def test_a_key_from_one_stored_program_is_the_eager_key(cache):
    """folded_key: fold_in(key(seed), ...) without an eager program per operation."""
    from gencontrol_jax.tuning.pso import folded_key

    def eager(seed, *data):
        key = jax.random.key(seed)
        for d in data:
            key = jax.random.fold_in(key, d)
        return jax.random.key_data(key)

    stored = [(0, 3), (7, 2, 1), (2**31 - 1, 0), (12, 9)]  # two programs: 1 and 2 folds
    for case in [*stored, (-5, 9), (2**40, 1), (3,)]:  # (the last three eager)
        np.testing.assert_array_equal(jax.random.key_data(folded_key(*case)), eager(*case))
    pc.forget()
    before = dict(pc.stats)
    for case in stored:
        np.testing.assert_array_equal(jax.random.key_data(folded_key(*case)), eager(*case))
    assert pc.counts_since(before) == {"loaded": 2, "compiled": 0, "uncached": 0}


def _lowerings():
    """A list that gets one entry per program lowered (traced to MLIR) while registered."""
    seen = []

    def listener(name, duration, **kw):
        if name.endswith("jaxpr_to_mlir_module_duration"):
            seen.append(kw.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    return seen, listener


HOST_VALUES = """
import jax, numpy as np
import gencontrol_jax as gc
from gencontrol_jax.controllers.base import gain
from gencontrol_jax.scenario import truncated
from gencontrol_jax.tuning import Problem
from gencontrol_jax.tuning.space import ParameterSpace

case = gc.paper_case()
plant, scenario, objective = case
batch = Problem.build(*gc.uncertainty_batch(plant, truncated(scenario, 100), {"inductance": 0.3}))
ctrl = gc.get_template("adaptive_smc").default(case.nominal_values())
one = Problem.build(*batch.member(0), batch.objective)
lowered = []
jax.monitoring.register_event_duration_secs_listener(
    lambda name, d, **kw: name.endswith("jaxpr_to_mlir_module_duration")
    and lowered.append(kw.get("fun_name"))
)
values = [gain(1.25), gain(np.float32(3.0)), gain(np.arange(13.0))]
space = ParameterSpace.of(ctrl)
assert batch.leads(one)
assert [v.dtype for v in values] == [jax.numpy.result_type(float)] * 3
assert float(values[0]) == 1.25 and values[2].shape == (13,)
assert space.low.shape == (space.dim,) and space.log.dtype == bool
print(lowered)
"""


def test_host_values_reach_the_device_without_a_program():
    """A fresh worker compiled a conversion program for each shape jnp.asarray met (a
    candidate's gains, its search space, the nominal member's slice): none now (in a
    fresh process, so no program an earlier test compiled hides one)."""
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c", HOST_VALUES], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_the_reports_linear_analysis_is_loaded_not_traced(paper, nominal, cache):
    """The report's worker linearises the final loop: from stored programs, the same
    figures as traced ones."""
    from gencontrol_jax.analysis import analyse

    plant, scenario, _ = paper
    scenario = truncated(scenario, 1500)
    ctrl = gc.get_template("smc_boundary_layer").default(nominal)
    pc.enable(None)
    plain = analyse(plant, ctrl, scenario)
    pc.enable(cache)
    analyse(plant, ctrl, scenario)  # traced and stored
    pc.forget()
    seen, listener = _traces("_linearise_jit")
    before = dict(pc.stats)
    try:
        loaded = analyse(plant, ctrl, scenario)
    finally:
        _unregister(listener)
    assert seen == [] and pc.counts_since(before)["loaded"] == 2
    np.testing.assert_array_equal(loaded.poles_z, plain.poles_z)
    assert loaded.phase_margin == plain.phase_margin


def _setup_outputs(placeholder):
    """Every array a run's set-up program gives for a few shapes, seeds and swarm
    counts (keys as their data)."""
    from gencontrol_jax.tuning import pso

    out = []
    for pop, dim, swarms, seed in [(32, 5, 1, 0), (32, 5, 4, 3), (17, 3, 2, 7)]:
        strategy = pso._strategy(pop, dim)
        z = np.random.default_rng(seed).random((2, dim)).astype(np.float32)
        res = placeholder(jax.random.key(seed), z, strategy, 21, swarms)
        for x in jax.tree.leaves(res):
            key = jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
            out.append(np.asarray(jax.random.key_data(x) if key else x))
    return out


def test_the_set_up_programs_at_llvm_level_0_give_the_default_levels_bits(cache):
    """_placeholder and the folded key compile with LLVM's optimisations off (their
    compile, not their work, was the cost): the same bits as at XLA's default level,
    whether compiled here or loaded from the folder."""
    from gencontrol_jax.tuning import pso

    assert pso.SETUP_OPTIONS == {"xla_backend_optimization_level": 0}
    assert pso._placeholder._options == pso._folded_key._options == pso.SETUP_OPTIONS
    default = _setup_outputs(eqx.filter_jit(pso._placeholder.__wrapped__))
    plain_key = jax.random.key_data(eqx.filter_jit(pso._fold)(123, (4, 5)))
    before = dict(pc.stats)
    built = _setup_outputs(pso._placeholder)
    built_key = jax.random.key_data(pso._folded_key(123, (4, 5)))
    assert pc.counts_since(before) == {"loaded": 0, "compiled": 4, "uncached": 0}
    pc.forget()
    before = dict(pc.stats)
    loaded = _setup_outputs(pso._placeholder)
    loaded_key = jax.random.key_data(pso._folded_key(123, (4, 5)))
    assert pc.counts_since(before) == {"loaded": 4, "compiled": 0, "uncached": 0}
    for a, b, c in zip(default, built, loaded, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    np.testing.assert_array_equal(built_key, plain_key)
    np.testing.assert_array_equal(loaded_key, plain_key)


@pytest.mark.parametrize("stored", [True, False], ids=["program-cache", "filter-jit"])
def test_compiler_options_reach_xla(tmp_path, stored):
    """The options are XLA's, compiled with, in the stored path and in the plain one: a
    value XLA cannot read is its error (a program compiled at the default level under a
    key that says otherwise would not raise)."""
    from gencontrol_jax.tuning.pso import _fold

    pc.enable(tmp_path / "programs" if stored else None)
    pc.forget()
    try:
        bogus = pc.jit(compiler_options={"xla_backend_optimization_level": "bogus"})(_fold)
        with pytest.raises(jax.errors.JaxRuntimeError, match="xla_backend_optimization_level"):
            bogus(7, (1, 2))
    finally:
        pc.enable(None)
        pc.forget()


def test_compiler_options_are_part_of_a_programs_key(cache):
    """One function under two sets of XLA options: two programs, each loaded back as
    stored (a key without the options would give the second the first's program)."""
    from gencontrol_jax.tuning.pso import _fold

    plain = pc.jit(_fold)
    level0 = pc.jit(compiler_options={"xla_backend_optimization_level": 0})(_fold)
    before = dict(pc.stats)
    a, b = plain(7, (1, 2)), level0(7, (1, 2))
    assert pc.counts_since(before)["compiled"] == 2
    assert len(list(cache.glob("*.program"))) == 2
    pc.forget()
    c, d = level0(7, (1, 2)), plain(7, (1, 2))
    assert pc.counts_since(before) == {"loaded": 2, "compiled": 2, "uncached": 0}
    for k in (b, c, d):
        np.testing.assert_array_equal(jax.random.key_data(k), jax.random.key_data(a))


def test_threads_that_compile_at_once_share_the_persistent_cache_switch():
    """The first thread in turns JAX's persistent cache off, the last out turns it back
    on: the first to finish does not turn it on under one still compiling, and the last
    does not leave it off."""
    import threading

    was = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", True)
    try:
        first_in, second_in, first_out = threading.Event(), threading.Event(), threading.Event()

        def first():
            with pc._persistent_cache_off():
                first_in.set()
                second_in.wait(10)
            first_out.set()

        t = threading.Thread(target=first)
        t.start()
        assert first_in.wait(10)
        with pc._persistent_cache_off():
            second_in.set()
            assert first_out.wait(10)
            assert jax.config.jax_enable_compilation_cache is False  # still compiling here
        t.join(10)
        assert jax.config.jax_enable_compilation_cache is True
    finally:
        jax.config.update("jax_enable_compilation_cache", was)


def test_two_threads_that_need_one_program_compile_it_once(problem, nominal, cache):
    """A thread that asks for a program another thread is compiling waits for that one's
    compile (the per-program lock), and both get the same numbers."""
    import threading

    ctrl = load_controller_class(SMC).default(nominal)
    before = dict(pc.stats)
    seen, listener = _traces("_evaluate")
    results = [None, None]

    def run(i):
        results[i] = evaluate(problem, ctrl)

    try:
        threads = [threading.Thread(target=run, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    finally:
        _unregister(listener)
    assert len(seen) == 1  # one trace (two without the lock: each thread its own)
    assert pc.counts_since(before)["compiled"] == 1
    _same(results[0], results[1])


@pytest.mark.parametrize(
    "mesh, swarms", [("all", 1), ("one device", 1), ("all", 2), ("committed", 1), ("warn", 1)]
)
def test_the_optimiser_compiles_beside_the_scoring_program(problem, nominal, cache, mesh, swarms):
    """A first tune with the program cache on: the optimiser's programs (init, ask,
    tell) are traced and compiled once each, in a thread of their own started when the
    scoring program has been lowered (its backend compile runs outside the interpreter's
    lock), the scoring program in the caller's thread; and the swarm is the one whose
    optimiser programs compile at their first calls, to the bit. On a mesh of every
    device (the fitness replicated), of one (the fitness where the population is,
    uncommitted: a committed stand-in was keyed anew), with two swarms, with the
    problem committed to the one device of its mesh (the fitness committed there: an
    uncommitted stand-in was keyed anew); and under a JAX setting of the caller's own
    that the thread would not have (``numpy_rank_promotion``, part of a key): there the
    thread compiles nothing and the three compile in the caller's thread, once each."""
    import contextlib
    import threading

    from gencontrol_jax.tuning import pso

    compiled = []

    def listener(name, duration, **kw):
        if name.endswith("backend_compile_duration"):
            compiled.append((str(kw.get("fun_name")), threading.current_thread().name))

    def started(*args):  # the scoring program's compile waits for the thread here, so
        # that a loaded machine cannot let the steps reach the three first (they would
        # then compile them, once, in this thread: correct, but not what is tested)
        thread = original(*args)
        thread.join(120)
        return thread

    original = pso._compile_optimiser_beside
    ctrl = gc.get_template("smc_boundary_layer").default(nominal)
    kw = dict(key=jax.random.key(5), population=8, generations=3, swarms=swarms)
    if mesh in ("one device", "committed"):
        kw["devices"] = jax.devices()[-1:] if mesh == "committed" else jax.devices()[:1]
    if mesh == "committed":
        dyn, static = eqx.partition(problem, eqx.is_array)
        problem = eqx.combine(jax.device_put(dyn, jax.devices()[-1]), static)
    setting = jax.numpy_rank_promotion("warn") if mesh == "warn" else contextlib.nullcontext()
    jax.monitoring.register_event_duration_secs_listener(listener)
    pso._compile_optimiser_beside = started
    try:
        counts = dict(pso.TRACE_COUNTS)
        with setting:
            beside = tune(problem, ctrl, **kw)
        traced = {k: pso.TRACE_COUNTS[k] - counts[k] for k in counts}
    finally:
        pso._compile_optimiser_beside = original
        _unregister(listener)
    assert traced["optimiser"] == 3 and traced["score"] == 1  # (a stand-in keyed anew: 6)
    where = {name.split("(")[-1].rstrip(")"): thread for name, thread in compiled}
    here = threading.current_thread().name
    for fn in ("_init", "_ask", "_tell"):
        assert where[fn] == (here if mesh == "warn" else "gencontrol-optimiser-compile"), compiled
    assert where["_score"] == here, compiled
    pc.enable(cache.parent / "programs-after")  # a fresh folder: everything compiled anew
    pc.forget()
    pso._compile_optimiser_beside = lambda *args: None  # compiled at their first calls
    try:
        with setting:
            after = tune(problem, ctrl, **kw)
    finally:
        pso._compile_optimiser_beside = original
    assert beside.cost == after.cost
    np.testing.assert_array_equal(beside.unit_point, after.unit_point)
    np.testing.assert_array_equal(beside.best_history, after.best_history)


def test_work_started_after_lowering_never_fails_the_compile(problem, nominal, cache):
    """``after_lowering``'s callback runs once, in the compiling thread, between the
    lowering and the backend compile; one that raises leaves the call as it was."""
    ctrl = load_controller_class(SMC).default(nominal)
    calls = []

    def failing():
        calls.append(pc.stats["compiled"])
        raise RuntimeError("can't start new thread")

    with pc.after_lowering(failing):
        ev = evaluate(problem, ctrl)
        evaluate(problem, ctrl)  # (held: nothing compiled, no call)
    assert len(calls) == 1
    pc.enable(None)
    _same(ev, evaluate(problem, ctrl))


def test_the_seconds_of_a_trace_a_compile_and_a_load_are_logged(cache, monkeypatch):
    """Each compiled program logs its trace and its compile apart, each loaded one its
    load; times_since sums them since a point (the attempt's tuned event reports it)."""
    # (this module's functions keyed like the library's: a test's own is not cached)
    monkeypatch.setattr(pc, "_PACKAGES", (*pc._PACKAGES, __name__.split(".")[0]))

    @pc.jit
    def slow_to_trace(x):
        time.sleep(0.3)  # (Python in the body runs at trace time only)
        return x * 2.0

    before = dict(pc.stats)
    np.testing.assert_array_equal(slow_to_trace(np.ones(3, np.float32)), 2.0)
    (built,) = pc.build_log[before["timed"] :]
    assert built["function"] == "slow_to_trace"
    assert built["trace_s"] >= 0.3 and 0.0 < built["compile_s"] < built["trace_s"]
    slow_to_trace(np.ones(3, np.float32))  # held: nothing new
    assert pc.stats["timed"] == before["timed"] + 1
    pc.forget()
    t0 = time.perf_counter()
    slow_to_trace(np.ones(3, np.float32))  # loaded, not traced: no sleep
    assert time.perf_counter() - t0 < 0.3
    (loaded,) = pc.build_log[before["timed"] + 1 :]
    assert loaded["function"] == "slow_to_trace" and "trace_s" not in loaded
    assert loaded["load_s"] > 0.0
    total = pc.times_since(before)
    assert total == {
        "trace": built["trace_s"],
        "compile": built["compile_s"],
        "load": loaded["load_s"],
    }
