"""Untrusted controller code: static checks, then a smoke run in a child process.

A candidate is Python source defining exactly one controller class on the
library's interface (a subclass of ``AbstractController`` with a ``default(nominal)``
classmethod). Before the library runs it:

1. **Static check** (:func:`check_source`): it must parse, import only
   ``jax``/``jax.numpy``/``jax.lax``/``equinox``/``math`` and
   ``gencontrol_jax.controllers.base``; it may not touch dunder or private
   attributes, name dunders, call ``exec``/``eval``/``open``/``getattr``/... or use
   ``global``/``nonlocal``.
2. **Smoke run** (:func:`smoke_test`) in a child process with a wall-time and a
   memory limit: load the class with restricted builtins, build it from the nominal
   values, check its bounds and gains, run one control step (a finite scalar input,
   a state of the same structure) and a short closed-loop simulation for a few gain
   sets. A hang, crash or memory blow-up kills only the child.
3. **Load** (:func:`load_controller_class`): exec in this process with the same
   restricted builtins, only after 1 and 2 passed.

Every failure is a :class:`CheckResult` with a one-line reason; nothing raises
into the design loop.
"""

import ast
import builtins
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ALLOWED_MODULES = {
    "jax",
    "jax.numpy",
    "jax.lax",
    "equinox",
    "math",
    "gencontrol_jax.controllers.base",
}
FORBIDDEN_CALLS = {
    "exec",
    "eval",
    "compile",
    "open",
    "getattr",
    "setattr",
    "delattr",
    "globals",
    "locals",
    "vars",
    "input",
    "breakpoint",
    "help",
    "exit",
    "quit",
    "memoryview",
    "type",
    "object",
    "dir",
    "id",
    "hasattr",
    "super",
}
ALLOWED_DUNDER_DEFS = {"__call__", "__check_init__"}
SAFE_BUILTINS = (
    "abs",
    "all",
    "any",
    "bool",
    "dict",
    "enumerate",
    "float",
    "int",
    "isinstance",
    "len",
    "list",
    "max",
    "min",
    "pow",
    "range",
    "reversed",
    "round",
    "sorted",
    "sum",
    "tuple",
    "zip",
    "classmethod",
    "staticmethod",
    "property",
    "ValueError",
    "TypeError",
    "KeyError",
    "Exception",
    "ArithmeticError",
    "ZeroDivisionError",
    "True",
    "False",
    "None",
    "NotImplementedError",
)


@dataclass(frozen=True)
class CheckResult:
    ok: bool
    reason: str = ""
    stage: str = ""
    class_name: str = ""
    info: dict | None = None


class SandboxError(ValueError):
    pass


def check_source(source: str) -> CheckResult:
    """Static allow-list check of candidate source (no code is run)."""
    if not isinstance(source, str) or not source.strip():
        return CheckResult(False, "empty source", "parse")
    if len(source) > 100_000:
        return CheckResult(False, "source longer than 100,000 characters", "parse")
    try:
        tree = ast.parse(source)
    except SyntaxError as e:
        return CheckResult(False, f"syntax error at line {e.lineno}: {e.msg}", "parse")
    for node in ast.walk(tree):
        problem = _check_node(node)
        if problem:
            line = getattr(node, "lineno", "?")
            return CheckResult(False, f"line {line}: {problem}", "static")
    classes = [n for n in tree.body if isinstance(n, ast.ClassDef)]
    if len(classes) != 1:
        return CheckResult(
            False, f"expected exactly one class definition, found {len(classes)}", "static"
        )
    for n in tree.body:
        if not isinstance(
            n,
            ast.Import
            | ast.ImportFrom
            | ast.ClassDef
            | ast.FunctionDef
            | ast.Assign
            | ast.AnnAssign,
        ) and not _is_docstring(n):
            return CheckResult(
                False,
                f"line {n.lineno}: only imports, constants, functions and "
                "one class may appear at module level",
                "static",
            )
    return CheckResult(True, "", "static", classes[0].name)


def _is_docstring(node) -> bool:
    return (
        isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Constant)
        and isinstance(node.value.value, str)
    )


def _check_node(node) -> str | None:
    if isinstance(node, ast.Import):
        for a in node.names:
            if a.name not in ALLOWED_MODULES:
                return f"import of '{a.name}' is not allowed"
    elif isinstance(node, ast.ImportFrom):
        mod = node.module or ""
        if node.level or (
            mod not in ALLOWED_MODULES
            and not any(f"{mod}.{a.name}" in ALLOWED_MODULES for a in node.names)
        ):
            return f"import from '{'.' * node.level}{mod}' is not allowed"
        if any(a.name == "*" for a in node.names):
            return "star imports are not allowed"
    elif isinstance(node, ast.Attribute):
        if node.attr.startswith("_"):
            return f"access to private/dunder attribute '{node.attr}' is not allowed"
    elif isinstance(node, ast.Name):
        if node.id.startswith("__"):
            return f"use of dunder name '{node.id}' is not allowed"
        if node.id in FORBIDDEN_CALLS:
            return f"use of '{node.id}' is not allowed"
    elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
        if isinstance(node, ast.AsyncFunctionDef):
            return "async functions are not allowed"
        if node.name.startswith("__") and node.name not in ALLOWED_DUNDER_DEFS:
            return f"defining '{node.name}' is not allowed"
    elif isinstance(node, ast.Global | ast.Nonlocal):
        return "global/nonlocal statements are not allowed"
    elif isinstance(node, ast.Await | ast.Yield | ast.YieldFrom | ast.AsyncWith | ast.AsyncFor):
        return "generators and async code are not allowed"
    elif isinstance(node, ast.Constant) and isinstance(node.value, str) and "__" in node.value:
        return "string constants containing '__' are not allowed"
    return None


def _restricted_import(name, globals=None, locals=None, fromlist=(), level=0):
    if level or (
        name not in ALLOWED_MODULES
        and not any(f"{name}.{f}" in ALLOWED_MODULES for f in fromlist or ())
    ):
        raise ImportError(f"import of '{name}' is not allowed")
    return builtins.__import__(name, globals, locals, fromlist, level)


def restricted_globals() -> dict:
    safe = {n: getattr(builtins, n) for n in SAFE_BUILTINS if hasattr(builtins, n)}
    safe["__build_class__"] = builtins.__build_class__
    safe["__import__"] = _restricted_import
    return {"__builtins__": safe, "__name__": "gencontrol_candidate"}


def load_controller_class(source: str):
    """Exec checked source with restricted builtins; return its controller class."""
    from ..controllers import AbstractController

    static = check_source(source)
    if not static.ok:
        raise SandboxError(static.reason)
    namespace = restricted_globals()
    exec(compile(source, "<candidate>", "exec"), namespace)  # checked above
    classes = [
        v
        for v in namespace.values()
        if isinstance(v, type)
        and issubclass(v, AbstractController)
        and v.__module__ == "gencontrol_candidate"
    ]
    if len(classes) != 1:
        raise SandboxError(
            f"the source must define exactly one AbstractController subclass, found {len(classes)}"
        )
    cls = classes[0]
    if not isinstance(cls.__dict__.get("default"), classmethod):
        raise SandboxError(f"{cls.__name__} must define a classmethod default(nominal)")
    return cls


def smoke_test(
    source: str,
    plant,
    scenario,
    nominal: dict,
    *,
    timeout: float = 60.0,
    memory_mb: int = 3000,
    smoke_periods: int = 400,
    n_gain_sets: int = 4,
) -> CheckResult:
    """Static check, then trace + short simulations in a child process with limits."""
    static = check_source(source)
    if not static.ok:
        return static
    with tempfile.TemporaryDirectory() as tmp:
        job, out = Path(tmp) / "job.pkl", Path(tmp) / "out.pkl"
        job.write_bytes(
            pickle.dumps(
                {
                    "source": source,
                    "plant": plant,
                    "scenario": scenario,
                    "nominal": nominal,
                    "periods": smoke_periods,
                    "n_gain_sets": n_gain_sets,
                }
            )
        )
        env = {**os.environ, "GENCONTROL_HOST_DEVICES": "1", "JAX_PLATFORMS": "cpu"}
        err_path = Path(tmp) / "stderr.txt"
        with open(err_path, "wb") as err:
            proc = subprocess.Popen(
                [sys.executable, "-m", "gencontrol_jax.search._child", str(job), str(out)],
                stdout=subprocess.DEVNULL,
                stderr=err,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
            )
            reason = _watch(proc, timeout, memory_mb)
        stderr = err_path.read_text(errors="replace")[-2000:]
        if reason:
            return CheckResult(False, reason, "smoke", static.class_name)
        if not out.exists():
            tail = stderr.strip().splitlines()[-1] if stderr.strip() else "no output"
            return CheckResult(
                False,
                f"the check process crashed (exit {proc.returncode}): {tail}",
                "smoke",
                static.class_name,
            )
        result = pickle.loads(out.read_bytes())
    return CheckResult(
        result["ok"], result.get("reason", ""), "smoke", static.class_name, result.get("info")
    )


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _watch(proc: subprocess.Popen, timeout: float, memory_mb: int) -> str:
    start = time.monotonic()
    while proc.poll() is None:
        if time.monotonic() - start > timeout:
            _kill(proc)
            return f"timed out after {timeout:.0f} s (hang at import, trace or run time)"
        if _rss_mb(proc.pid) > memory_mb:
            _kill(proc)
            return f"exceeded the memory limit of {memory_mb} MB"
        time.sleep(0.05)
    return ""


def _kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        proc.kill()
    proc.wait()
