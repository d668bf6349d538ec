"""Compiled programs kept across processes, found without tracing them again.

JAX's persistent compilation cache (which the workers enable) saves XLA's compile, but
its key is the lowered program: every new process still traces and lowers each program
before it can look it up, and for a design attempt that is most of the wait (a warm
attempt traced and lowered for ~7 s to run ~1.5 s of simulation). This cache keys a
compiled program on what determines it *before* tracing:

- the function and every static (non-array) argument, fingerprinted by value: classes
  and functions of the library and its pinned dependencies by name (their code is in the
  library fingerprint below), a candidate's class by its source, closures, partials,
  dataclasses and plain objects by their contents;
- every array argument's shape, dtype, weak type and sharding (values are inputs);
- the library fingerprint: the bytes of every ``gencontrol_jax`` source file, the
  versions of jax, jaxlib, equinox, diffrax, evosax, optax, lineax, optimistix and numpy,
  Python's version, JAX's configuration, the ``GENCONTROL_*``, ``JAX_*`` and
  ``XLA_FLAGS`` environment, the devices and the CPU's model and feature flags.

Anything it cannot fingerprint (a class or function defined outside the library and its
dependencies, as a user's own plant in a notebook; an object without a stable value) is
not cached: the call goes to ``eqx.filter_jit`` as before. A hit loads the executable
(:mod:`jax.experimental.serialize_executable`) and calls it with the arrays; a miss
traces, compiles (through the persistent cache), runs and stores it.

It is off unless :func:`enable` names a folder; the candidate workers enable it beside
their compilation cache (``GENCONTROL_COMPILATION_CACHE``, ``off`` disables both). Only
trusted library code writes and reads it (the workers' own code, not a candidate's).
"""

import contextlib
import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import os
import pickle
import platform
import struct
import sys
import threading
import time
import types
import weakref
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

_DIR: Path | None = None
# roots of the modules whose classes and functions are keyed by name: their code is in
# the library fingerprint (gencontrol_jax's bytes, the others' versions, the stdlib's
# Python version)
_PACKAGES = (
    "gencontrol_jax",
    "jax",
    "jaxlib",
    "equinox",
    "diffrax",
    "evosax",
    "optax",
    "lineax",
    "optimistix",
    "numpy",
)
_STDLIB = ("builtins", "functools", "operator", "math", "typing", "abc", "dataclasses", "enum")
_CANDIDATE_MODULE = "gencontrol_candidate"
# candidate code: its namespace (by id, kept alive here) -> its source
_CANDIDATES: dict[int, tuple[dict, str]] = {}
#: programs this process got: "loaded" (a stored program, no trace), "compiled" (traced,
#: compiled and stored), "uncached" (an argument without a fingerprint: eqx.filter_jit),
#: "unstored" (compiled, but not storable), "broken" (a stored program that failed to
#: run, compiled again); "why" is the last uncached call's reason
stats: dict = {
    "loaded": 0,
    "compiled": 0,
    "uncached": 0,
    "unstored": 0,
    "broken": 0,
    "timed": 0,
    "why": "",
}


#: the functions whose programs this process compiled (traced), in order (as many as
#: ``stats["compiled"]``), and those whose stored programs it loaded (``stats["loaded"]``)
compiled_log: list[str] = []
loaded_log: list[str] = []
#: how long each program this process got took, in order (``stats["timed"]`` of them):
#: ``{"function", "trace_s", "compile_s"}`` for a compiled one (tracing and lowering,
#: then XLA's compile), ``{"function", "load_s"}`` for a loaded one (reading the stored
#: executable and loading it; not its first run, which is the call's own work). A
#: program built while another is traced (a cached function called with arrays inside
#: another's trace: no path of the library does) counts in the outer one's trace too.
build_log: list[dict] = []


_COUNT_LOCK = threading.Lock()


def _count(kind: str, log: list[str] | None = None, name: str = "") -> None:
    """One more of ``kind`` in :data:`stats`, and a program's name in ``log`` where it
    has one (together, under one lock: threads compile at once, and
    :func:`compiled_since` slices the log by the count)."""
    with _COUNT_LOCK:
        stats[kind] += 1
        if log is not None:
            log.append(name)


def counts_since(before: dict) -> dict:
    """How many programs were loaded, compiled or left uncached since ``before`` (a copy
    of :data:`stats`)."""
    return {k: stats[k] - before.get(k, 0) for k in ("loaded", "compiled", "uncached")}


def compiled_since(before: dict) -> list[str]:
    """The functions compiled since ``before`` (a copy of :data:`stats`)."""
    return compiled_log[before.get("compiled", 0) :]


def loaded_since(before: dict) -> list[str]:
    """The functions whose stored programs were loaded since ``before``."""
    return loaded_log[before.get("loaded", 0) :]


def _timed(**entry) -> None:
    with _COUNT_LOCK:
        stats["timed"] += 1
        build_log.append(entry)


def timed_since(before: dict) -> list[dict]:
    """The :data:`build_log` entries since ``before`` (a copy of :data:`stats`)."""
    return build_log[before.get("timed", 0) :]


def times_since(before: dict) -> dict:
    """Seconds this process spent getting its programs since ``before`` (a copy of
    :data:`stats`), summed over them: ``trace`` (tracing and lowering), ``compile``
    (XLA's backend compile) and
    ``load`` (stored programs read and loaded). Programs built in threads at once
    overlap: these are the threads' seconds, not wall time."""
    out = {"trace": 0.0, "compile": 0.0, "load": 0.0}
    for e in timed_since(before):
        for k in out:
            out[k] += e.get(f"{k}_s", 0.0)
    return out


class Unkeyable(Exception):
    """An argument has no fingerprint that determines the program; not cached."""


def enable(directory: str | os.PathLike | None) -> None:
    """Keep compiled programs in ``directory`` (``None``: off)."""
    global _DIR
    _DIR = Path(directory) if directory is not None else None
    if _DIR is not None:
        _DIR.mkdir(parents=True, exist_ok=True)


def register_candidate(namespace: dict, source: str) -> None:
    """Candidate code executed in ``namespace`` from ``source``: its classes and
    functions are keyed by that source."""
    _CANDIDATES[id(namespace)] = (namespace, source)


# --- fingerprints -------------------------------------------------------------------


def _sources() -> list[Path]:
    root = Path(__file__).parent
    return sorted(root.rglob("*.py"))


def _stat(paths: list[Path]) -> tuple:
    out = []
    for p in paths:
        try:
            st = p.stat()
            out.append((str(p), st.st_mtime_ns, st.st_size))
        except OSError:
            out.append((str(p), None, None))
    return tuple(out)


def _sources_unchanged() -> bool:
    """Are the library's files those this process imported (same names, sizes, times)?
    A program traced from code edited since would be stored under the new code's key."""
    return _stat(_sources()) == _IMPORTED_SOURCES


@functools.cache
def library_fingerprint() -> str:
    """The library's code as this process imported it (its files' bytes when this module
    was imported), the dependencies' versions, Python's version and the CPU."""
    h = hashlib.sha256(_IMPORTED_SOURCE_DIGEST.encode())
    for name in ("jax", "jaxlib", *_PACKAGES[2:], "ml_dtypes"):
        try:
            h.update(f"{name}={importlib.metadata.version(name)};".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{name}=none;".encode())
    h.update(sys.version.encode())
    h.update(platform.machine().encode())
    h.update(_cpu().encode())
    return h.hexdigest()


def _cpu() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor()
    keep = [ln for ln in lines if ln.startswith(("model name", "flags", "Features"))]
    return "\n".join(sorted(set(keep)))


# environment variables of the library that change no program
_NOT_PROGRAM = {
    "GENCONTROL_COMPILATION_CACHE",
    "GENCONTROL_WORKER_LIMITS",
    "GENCONTROL_ISOLATION",
    "GENCONTROL_PROMPTS",
}


def _environment() -> bytes:
    env = sorted(
        (k, v)
        for k, v in os.environ.items()
        if (k.startswith(("GENCONTROL_", "JAX_")) or k == "XLA_FLAGS") and k not in _NOT_PROGRAM
    )
    config = sorted(
        (k, repr(v))
        for k, v in jax.config.values.items()
        if "cache" not in k and isinstance(v, (bool, int, float, str, type(None)))
    )
    devices = [(d.id, d.platform, d.device_kind) for d in jax.devices()]
    mesh = repr(jax.sharding.get_abstract_mesh())  # an ambient mesh (jax.set_mesh)
    return repr((env, config, devices, mesh)).encode()


def _importable(obj) -> bool:
    """Is ``obj`` reachable as ``module.qualname`` (so its name determines it)?"""
    module = sys.modules.get(getattr(obj, "__module__", None) or "")
    qualname = getattr(obj, "__qualname__", "")
    if module is None or "<" in qualname:
        return False
    target = module
    for part in qualname.split("."):
        target = getattr(target, part, None)
    # (a function under a decorator of this module: the name holds the wrapper)
    return target is obj or getattr(target, "__wrapped__", None) is obj


def _trusted(module: str | None) -> bool:
    root = (module or "").split(".")[0]
    return root in _PACKAGES or root in _STDLIB


def _candidate_source(globals_: dict) -> str:
    entry = _CANDIDATES.get(id(globals_))
    if entry is None or entry[0] is not globals_:
        raise Unkeyable("candidate code without a registered source")
    return entry[1]


class _Fingerprint:
    def __init__(self):
        self.h = hashlib.sha256()
        self.active: set[int] = set()

    def put(self, *parts) -> None:
        for p in parts:
            self.h.update(repr(p).encode())
            self.h.update(b"\x00")

    def type_(self, cls: type) -> None:
        module = getattr(cls, "__module__", None)
        if module == _CANDIDATE_MODULE:
            functions = [v for v in vars(cls).values() if isinstance(v, types.FunctionType)]
            methods = [f.__func__ for f in vars(cls).values() if isinstance(f, (classmethod,))]
            code = functions + methods
            if not code:
                raise Unkeyable(f"candidate class {cls.__qualname__} without methods")
            self.put("candidate-class", cls.__qualname__, _candidate_source(code[0].__globals__))
            return
        if (_trusted(module) and _importable(cls)) or module == "builtins":
            self.put("type", module, cls.__qualname__)
            return
        raise Unkeyable(f"class {module}.{getattr(cls, '__qualname__', cls)}")

    def function(self, fn) -> None:
        module = getattr(fn, "__module__", None)
        if module == _CANDIDATE_MODULE:
            self.put("candidate-fn", fn.__qualname__, _candidate_source(fn.__globals__))
        elif _trusted(module) and _importable(fn):
            self.put("fn", module, fn.__qualname__)
            return
        elif _trusted(module):
            # two lambdas of one line share a name and a line: their code tells them apart
            self.put("local-fn", module, fn.__qualname__)
            self.code(fn.__code__)
        else:
            raise Unkeyable(f"function {module}.{getattr(fn, '__qualname__', fn)}")
        self.value(fn.__defaults__)
        self.value(fn.__kwdefaults__)
        for cell in fn.__closure__ or ():
            try:
                contents = cell.cell_contents
            except ValueError:  # an empty cell
                contents = None
            self.value(contents)

    def code(self, code: types.CodeType) -> None:
        """A code object by its contents (``marshal.dumps`` is not stable: it marks objects
        by their reference counts at the time)."""
        self.put("code", code.co_name, code.co_argcount, code.co_kwonlyargcount)
        self.h.update(code.co_code)
        self.put(code.co_names, code.co_varnames, code.co_freevars, code.co_cellvars)
        for c in code.co_consts:
            if isinstance(c, types.CodeType):
                self.code(c)
            else:
                self.put(type(c).__name__, c)

    def treedef(self, td) -> None:
        data = td.node_data()
        if data is None:
            self.put("leaf")
            return
        cls, aux = data
        self.type_(cls)
        self.value(aux)
        children = td.children()
        self.put(len(children))
        for child in children:
            self.treedef(child)

    def value(self, obj) -> None:
        kind = type(obj)
        if kind is float:  # by its bits: -0.0, and a NaN's sign, are values of their own
            self.put("float", struct.pack("<d", obj).hex())
            return
        if kind is complex:
            self.put("complex", struct.pack("<dd", obj.real, obj.imag).hex())
            return
        if obj is None or kind in (bool, int, str, bytes):
            self.put(kind.__name__, obj)
            return
        key = id(obj)
        if key in self.active:
            raise Unkeyable("a reference cycle")
        self.active.add(key)
        try:
            self._value(obj)
        finally:
            self.active.discard(key)

    def _value(self, obj) -> None:
        if isinstance(obj, enum.Enum):
            self.type_(type(obj))
            self.put(obj.name)
        elif isinstance(obj, (int, float, complex, str, bytes)):  # a subclass (not an enum)
            self.type_(type(obj))
            self.put(repr(obj))
        elif isinstance(obj, (tuple, list)):
            if type(obj) not in (tuple, list):  # a named tuple
                self.type_(type(obj))
            self.put(type(obj).__name__, len(obj))
            for x in obj:
                self.value(x)
        elif isinstance(obj, dict):
            self.put("dict", len(obj))
            for k in obj:  # in order: code that iterates over it sees that order
                self.value(k)
                self.value(obj[k])
        elif isinstance(obj, (set, frozenset)):
            # each element by value, in the order of their fingerprints (a set's own order
            # and its elements' reprs may differ between processes)
            digests = []
            for x in obj:
                sub = _Fingerprint()
                sub.active = self.active
                sub.value(x)
                digests.append(sub.h.hexdigest())
            self.put(type(obj).__name__, sorted(digests))
        elif isinstance(obj, type):
            self.type_(obj)
        elif isinstance(obj, jax.tree_util.PyTreeDef):
            self.treedef(obj)
        elif isinstance(obj, jax.core.Tracer):
            raise Unkeyable("a tracer")
        elif isinstance(obj, jax.Array):
            if jax.dtypes.issubdtype(obj.dtype, jax.dtypes.prng_key):
                self.put("key", str(obj.dtype))
                obj = jax.random.key_data(obj)
            self.put("jax-array", obj.shape, str(obj.dtype), obj.weak_type)
            self.h.update(np.asarray(obj).tobytes())
        elif isinstance(obj, np.ndarray):
            if obj.dtype == object:
                raise Unkeyable("an object array")
            self.put("ndarray", obj.shape, str(obj.dtype))
            self.h.update(np.ascontiguousarray(obj).tobytes())
        elif isinstance(obj, (np.generic, np.dtype)):
            self.put(type(obj).__name__, str(obj), repr(obj))
        elif isinstance(obj, jax.sharding.Mesh):
            self.put("mesh", obj.axis_names, obj.devices.shape, [d.id for d in obj.devices.flat])
            self.put(repr(getattr(obj, "axis_types", None)))
        elif isinstance(obj, jax.sharding.NamedSharding):
            self.put("named-sharding", repr(obj.spec), obj.memory_kind)
            self.value(obj.mesh)
        elif isinstance(obj, jax.sharding.PartitionSpec):
            self.put("spec", repr(obj))
        elif isinstance(obj, jax.sharding.SingleDeviceSharding):
            self.put("single-device", [d.id for d in obj.device_set], obj.memory_kind)
        elif isinstance(obj, types.FunctionType):
            self.function(obj)
        elif isinstance(obj, types.BuiltinFunctionType):
            if not (_trusted(obj.__module__) and _importable(obj)):
                raise Unkeyable(f"builtin {obj!r}")
            self.put("builtin", obj.__module__, obj.__qualname__)
        elif isinstance(obj, types.MethodType):
            self.put("method")
            self.value(obj.__func__)
            self.value(obj.__self__)
        elif isinstance(obj, functools.partial):
            self.put("partial")
            self.value(obj.func)
            self.value(obj.args)
            self.value(obj.keywords)
        elif hasattr(obj, "__wrapped__") and callable(obj):  # jax.jit's, custom_jvp's
            # by name only where the name is the object (jnp.sin): a wrapper's own
            # settings (shardings, a custom derivative) are not in its __wrapped__
            if not (_trusted(getattr(obj, "__module__", None)) and _importable(obj)):
                raise Unkeyable(f"wrapped callable {obj!r}")
            self.put("wrapped", obj.__module__, obj.__qualname__)
        else:
            self._object(obj)

    def _object(self, obj) -> None:
        cls = type(obj)
        self.type_(cls)
        leaves, td = jax.tree.flatten(obj, is_leaf=lambda x: x is not obj)
        if td.node_data() is not None and td.node_data()[0] is cls:
            # a pytree node (an equinox module held statically): its structure and leaves
            self.treedef(td)
            for leaf in leaves:
                self.value(leaf)
        elif dataclasses.is_dataclass(obj):
            for f in dataclasses.fields(obj):
                self.put(f.name)
                self.value(getattr(obj, f.name, None))
        elif hasattr(obj, "__dict__") or hasattr(cls, "__slots__"):
            state = dict(getattr(obj, "__dict__", {}))
            for slot in getattr(cls, "__slots__", ()):
                if hasattr(obj, slot):
                    state[slot] = getattr(obj, slot)
            self.value(state)
        else:
            text = repr(obj)
            if " at 0x" in text:
                raise Unkeyable(f"{cls.__qualname__} has no stable value")
            self.put("repr", text)


def _key(fn: Callable, static, dyn_leaves, dyn_tree, options: tuple = ()) -> str:
    fp = _Fingerprint()
    fp.put("gencontrol-program-v1", library_fingerprint())
    fp.h.update(_environment())
    fp.function(fn)
    if options:  # (XLA's compile options, as the program was compiled with them)
        fp.put("compiler-options", *(f"{k}={v!r}" for k, v in options))
    static_leaves, static_tree = jax.tree.flatten(static)
    fp.treedef(static_tree)
    for leaf in static_leaves:
        fp.value(leaf)
    fp.treedef(dyn_tree)
    for a in dyn_leaves:
        sharding = getattr(a, "sharding", None)
        fp.put(np.shape(a), str(a.dtype), bool(getattr(a, "weak_type", False)))
        if isinstance(a, jax.Array) and jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            fp.put("key-impl", str(jax.random.key_impl(a)))
        fp.value(sharding if isinstance(a, jax.Array) else None)
        fp.put(getattr(a, "_committed", None) if isinstance(a, jax.Array) else "np")
    return fp.h.hexdigest()


_MEMO_SIZE = 1024


def _memo_key(static, dyn_leaves, dyn_tree) -> tuple:
    """What tells calls apart within this process, cheaply, for the memo of their keys:
    the static parts by hash and equality, as ``jax.jit`` and ``eqx.filter_jit`` tell
    static arguments apart (JAX's contract: static arguments are hashable and immutable),
    each static leaf with its type and a float by its bits (1, 1.0 and True, 0.0 and -0.0
    are equal in Python, not in a program); the arrays by type, shape, dtype, weak type,
    sharding and commitment; the library fingerprint and the environment as :func:`_key`
    reads them. Raises ``TypeError`` for an unhashable static part (no memo then)."""
    static_leaves, static_tree = jax.tree.flatten(static)
    tagged = tuple(
        (float, struct.pack("<d", x))
        if type(x) is float
        else (complex, struct.pack("<dd", x.real, x.imag))
        if type(x) is complex
        else (type(x), x)
        for x in static_leaves
    )
    arrays = tuple(
        (
            type(a),
            np.shape(a),
            a.dtype,
            getattr(a, "weak_type", None),
            getattr(a, "sharding", None),
            getattr(a, "_committed", None),
        )
        for a in dyn_leaves
    )
    env = _environment()
    env = _ENVIRONMENTS.setdefault(env, env)  # one copy of each (~5 KB) for every entry
    memo = (library_fingerprint(), env, static_tree, tagged, dyn_tree, arrays)
    hash(memo)
    return memo


_ENVIRONMENTS: dict[bytes, bytes] = {}


# --- the cached jit -----------------------------------------------------------------


class _Slot:
    """Where an output array goes in a stored program's output structure."""


def _is_slot(x) -> bool:
    return isinstance(x, _Slot)


@dataclasses.dataclass
class _Entry:
    call: Callable  # flat arrays -> flat outputs
    out_tree: object
    out_static: object


_INSTANCES: "weakref.WeakSet[_CachedJit]" = weakref.WeakSet()


_CACHE_OFF_LOCK = threading.Lock()
_cache_off_depth = 0
_cache_off_was = False


@contextlib.contextmanager
def _persistent_cache_off():
    """Compile, not load from JAX's persistent cache: an XLA:CPU executable loaded from
    there serialises without some of its kernels ("Function ... not found" when the
    stored copy runs). JAX decides once per process whether it uses that cache, so the
    decision is reset on the way in and out. Threads that compile at once share one
    switch: the first in turns the cache off, the last out restores it (a thread that
    restored it while another compiled would let that one load from it)."""
    from jax._src import compilation_cache

    global _cache_off_depth, _cache_off_was
    with _CACHE_OFF_LOCK:
        if _cache_off_depth == 0:
            _cache_off_was = jax.config.jax_enable_compilation_cache
            jax.config.update("jax_enable_compilation_cache", False)
            compilation_cache.reset_cache()
        _cache_off_depth += 1
    try:
        yield
    finally:
        with _CACHE_OFF_LOCK:
            _cache_off_depth -= 1
            if _cache_off_depth == 0:
                jax.config.update("jax_enable_compilation_cache", _cache_off_was)
                compilation_cache.reset_cache()


def keyed_alike() -> Callable[[], bool]:
    """A check, to call in another thread, of whether this cache would key a program
    there as in the calling thread now (JAX's settings and an ambient mesh are part of a
    key, and some hold for the thread that set them only)."""
    here = _environment()
    return lambda: _environment() == here


_AFTER_LOWERING = threading.local()


@contextlib.contextmanager
def after_lowering(callback: Callable[[], None]):
    """Within the block, ``callback()`` is called (once, in this thread) when a program
    this thread compiles has been traced and lowered, before XLA's backend compile,
    which runs outside the interpreter's lock: work started there (another thread's
    tracing) overlaps the compile. Not called when no program is compiled (every call
    loaded or held)."""
    previous = getattr(_AFTER_LOWERING, "callback", None)
    _AFTER_LOWERING.callback = callback
    try:
        yield
    finally:
        _AFTER_LOWERING.callback = previous


def _lowered() -> None:
    callback = getattr(_AFTER_LOWERING, "callback", None)
    if callback is not None:
        _AFTER_LOWERING.callback = None  # (once)
        try:
            callback()
        except Exception:  # (work started beside a compile: never the compile's failure)
            pass


def forget() -> None:
    """Drop the programs this process holds: the next call of each loads it from the
    folder, as a new process would."""
    for f in _INSTANCES:
        f._loaded.clear()
        f._keys.clear()
        with f._locks_lock:
            f._locks.clear()


class _CachedJit:
    def __init__(self, fn: Callable, compiler_options: dict | None = None):
        functools.update_wrapper(self, fn)
        self._fn = fn
        self._options = dict(compiler_options or {})
        self._option_items = tuple(sorted(self._options.items()))  # (part of the key)
        jit_options = {"compiler_options": self._options} if self._options else {}
        self._jit = eqx.filter_jit(fn, **jit_options)
        self._loaded: dict[str, _Entry] = {}
        self._keys: dict[tuple, str] = {}  # _memo_key -> _key
        self._locks: dict[str, threading.RLock] = {}  # key -> its build's (_building)
        self._locks_lock = threading.Lock()
        _INSTANCES.add(self)

    def __call__(self, *args, **kwargs):
        if _DIR is None or kwargs:
            return self._jit(*args, **kwargs)
        dyn, static = eqx.partition(args, eqx.is_array)
        leaves, dyn_tree = jax.tree.flatten(dyn)
        if any(isinstance(a, jax.core.Tracer) for a in leaves):
            return self._jit(*args)  # inside another transformation: traced as part of it
        try:
            key = self._key(static, leaves, dyn_tree)
        except Exception as e:  # Unkeyable, or any other failure (RecursionError among them)
            # (any failure to key a call is a reason not to cache it, never a failed call:
            # eqx.filter_jit then runs it, and raises if the arguments are at fault)
            _count("uncached")
            stats["why"] = f"{self._fn.__name__}: {e if isinstance(e, Unkeyable) else repr(e)}"
            return self._jit(*args)
        entry = self._loaded.get(key)
        if entry is None:
            with self._building(key):  # (another thread's build of it: waited for)
                entry = self._loaded.get(key)
                if entry is None:
                    t0 = time.perf_counter()
                    entry = self._load(key, leaves)
                    load_s = time.perf_counter() - t0
                    if entry is not None:
                        try:  # a stored program that cannot run is compiled again
                            out = jax.block_until_ready(entry.call(*leaves))
                        except jax.errors.JaxRuntimeError:
                            _count("broken")
                            (_DIR / f"{key}.program").unlink(missing_ok=True)
                            entry = None
                        else:
                            _count("loaded", loaded_log, self._fn.__name__)
                            _timed(function=self._fn.__name__, load_s=load_s)
                            self._loaded[key] = entry
                            return self._unflatten(entry, out)
                    _count("compiled", compiled_log, self._fn.__name__)
                    entry = self._loaded[key] = self._build(key, static, leaves, dyn_tree)
        return self._unflatten(entry, entry.call(*leaves))

    @contextlib.contextmanager
    def _building(self, key: str):
        """One thread at a time loads or compiles the program of ``key``: a thread that
        asks for it meanwhile waits for that one's (two threads that need the same
        program at once, as :func:`after_lowering`'s work and the calls after it)."""
        with self._locks_lock:
            lock = self._locks.setdefault(key, threading.RLock())
        with lock:
            yield

    def _key(self, static, leaves, dyn_tree) -> str:
        """The call's key, computed once per distinct call in this process (a swarm's
        chunks repeat one call: fingerprinting its arguments took ~10 ms each time).

        A memo hit is trusted only for a program this process holds: the memo compares
        static fields by ``==`` (as ``eqx.filter_jit`` does, so a hit runs the program
        filter_jit would), where the key tells apart values ``==`` merges (1 and 1.0,
        0.0 and -0.0 in a static field); every program stored or loaded is keyed by a
        fingerprint of its own call."""
        try:
            memo = _memo_key(static, leaves, dyn_tree)
            key = self._keys.get(memo)
        except Exception:  # an unhashable static part, a comparison that fails: no memo
            return _key(self._fn, static, leaves, dyn_tree, self._option_items)
        if key is None or key not in self._loaded:
            key = _key(self._fn, static, leaves, dyn_tree, self._option_items)
            if len(self._keys) >= _MEMO_SIZE:
                self._keys.clear()
            self._keys[memo] = key
        return key

    @staticmethod
    def _unflatten(entry: "_Entry", leaves):
        return eqx.combine(jax.tree.unflatten(entry.out_tree, leaves), entry.out_static)

    def _load(self, key: str, leaves) -> _Entry | None:
        path = _DIR / f"{key}.program"
        if not path.exists() or not _sources_unchanged():
            return None
        try:
            blob = pickle.loads(path.read_bytes())
            from jax.experimental.serialize_executable import deserialize_and_load

            by_id = {d.id: d for d in jax.devices()}
            devices = [by_id[i] for i in blob["devices"]]
            in_tree = jax.tree.structure((tuple(range(len(leaves))), {}))
            compiled = deserialize_and_load(
                blob["executable"],
                in_tree,
                jax.tree.structure(list(range(blob["n_out"]))),
                execution_devices=devices,
            )
            out_tree = jax.tree.structure(blob["out_skeleton"], is_leaf=_is_slot)
            out_static = blob["out_static"]
        except Exception:  # a damaged file, an executable this jaxlib cannot load, ...
            return None  # ... compiled again
        if out_tree.num_leaves != blob["n_out"]:
            return None
        return _Entry(compiled, out_tree, out_static)

    def _build(self, key: str, static, leaves, dyn_tree) -> _Entry:
        box = {}

        def flat(*arrays):
            out = self._fn(*eqx.combine(jax.tree.unflatten(dyn_tree, arrays), static))
            out_dyn, out_static = eqx.partition(out, eqx.is_array)
            out_leaves, out_tree = jax.tree.flatten(out_dyn)
            box["out"] = (out_tree, out_static)
            return out_leaves

        flat.__name__ = flat.__qualname__ = self._fn.__name__  # the program's name, as before
        t0 = time.perf_counter()
        lowered = jax.jit(flat, compiler_options=self._options or None).lower(*leaves)
        t1 = time.perf_counter()
        _lowered()
        t2 = time.perf_counter()  # (the callback starts work beside the compile: not timed)
        with _persistent_cache_off():
            compiled = lowered.compile()
        _timed(function=self._fn.__name__, trace_s=t1 - t0, compile_s=time.perf_counter() - t2)
        out_tree, out_static = box["out"]
        self._store(key, compiled, out_tree, out_static)
        return _Entry(compiled, out_tree, out_static)

    def _store(self, key: str, compiled, out_tree, out_static) -> None:
        from jax.experimental.serialize_executable import serialize

        unloaded = getattr(compiled._executable, "_unloaded_executable", None)
        if (
            unloaded is None
            or unloaded.host_callbacks
            or unloaded.ordered_effects
            or not _sources_unchanged()
        ):
            _count("unstored")
            return
        try:
            executable, _, _ = serialize(compiled)
            blob = pickle.dumps(
                {
                    "executable": executable,
                    "devices": [d.id for d in unloaded.device_list],
                    "n_out": out_tree.num_leaves,
                    # the structure as an object with slots for the arrays (a treedef's
                    # own pickle loses equinox's sentinels)
                    "out_skeleton": jax.tree.unflatten(out_tree, [_Slot()] * out_tree.num_leaves),
                    "out_static": out_static,
                }
            )
        except (NotImplementedError, ValueError, TypeError, AttributeError, pickle.PicklingError):
            _count("unstored")
            return
        path = _DIR / f"{key}.program"
        # one temporary name per process and thread: threads may store the same program
        tmp = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
        try:
            tmp.write_bytes(blob)
            os.replace(tmp, path)
        except OSError:
            _count("unstored")
            tmp.unlink(missing_ok=True)


def _digest_sources() -> str:
    h = hashlib.sha256()
    root = Path(__file__).parent
    for path in _sources():
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


# the code this process runs: its files as they were when the library was imported
_IMPORTED_SOURCES = _stat(_sources())
_IMPORTED_SOURCE_DIGEST = _digest_sources()


def jit(fn: Callable | None = None, *, compiler_options: dict | None = None) -> Callable:
    """``eqx.filter_jit(fn)``, with its compiled programs kept in the folder
    :func:`enable` names (arguments as ``filter_jit``'s: arrays traced, the rest static;
    positional only). ``compiler_options``: XLA's options for this function's programs
    (``jax.jit``'s), part of their key; ``jit(compiler_options=...)`` is a decorator."""
    if fn is None:
        return functools.partial(jit, compiler_options=compiler_options)
    return _CachedJit(fn, compiler_options)


__all__ = [
    "Unkeyable",
    "after_lowering",
    "compiled_since",
    "counts_since",
    "enable",
    "forget",
    "jit",
    "keyed_alike",
    "library_fingerprint",
    "loaded_since",
    "register_candidate",
]
