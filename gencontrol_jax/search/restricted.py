"""Compile and load untrusted controller source against the capability allow-list.

Two layers, both built from :data:`gencontrol_jax.search.capabilities.CAPABILITIES`:

1. :func:`check_source`: the structure a controller file may have (imports of allowed
   modules only; module level: imports, constants, pure helper functions and one
   class; no ``global``/``nonlocal``/``yield``/``async``/``match``, no decorators other
   than ``classmethod``/``staticmethod``/``property``, no class keywords such as
   ``metaclass=``, no special method other than ``__call__``/``__check_init__``, no
   string literal containing ``__``), then RestrictedPython's compile-time
   transformation, which rejects every name and attribute starting with ``_`` and
   turns every attribute read, subscript, iteration, unpacking and write into a call
   of a guard.
2. :func:`load_controller_class`: executes the transformed code in a fresh namespace
   whose only contents are the capability namespaces (:class:`Namespace`), the allowed
   builtins and the guards (:func:`guarded_getattr_for`): nothing reachable from there
   leads to a module, a file, a process or the interpreter.

Every failure is a :class:`CheckResult` or a :class:`SandboxError` with a one-line reason.
"""

import ast
import builtins
import operator
import warnings
from dataclasses import dataclass

from RestrictedPython import RestrictingNodeTransformer
from RestrictedPython.Guards import guarded_iter_unpack_sequence, guarded_unpack_sequence

from .capabilities import (
    BUILTINS,
    DECORATORS,
    DUNDER_DEFS,
    MODULES,
    CapabilityError,
    Namespace,
    build_namespaces,
    guarded_getattr_for,
)

MODULE_NAME = "gencontrol_candidate"
MAX_SOURCE = 100_000


@dataclass(frozen=True)
class CheckResult:
    ok: bool
    reason: str = ""
    stage: str = ""
    class_name: str = ""
    info: dict | None = None


class SandboxError(ValueError):
    pass


class _Policy(RestrictingNodeTransformer):
    """RestrictedPython's policy, plus what an equinox controller needs: annotated class
    fields (``kp: jnp.ndarray``, the annotation guarded like any expression) and the
    special methods of :data:`DUNDER_DEFS`."""

    def visit_AnnAssign(self, node):
        return self.node_contents_visit(node)

    def check_name(self, node, name, allow_magic_methods=False):
        if isinstance(node, ast.FunctionDef) and name in DUNDER_DEFS:
            return
        return super().check_name(node, name, allow_magic_methods)


def _structure(tree: ast.Module) -> str | None:
    """The first structural problem of a parsed candidate, or ``None``."""
    for node in ast.walk(tree):
        line = getattr(node, "lineno", "?")
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name not in MODULES:
                    return f"line {line}: import of '{a.name}' is not allowed"
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level or mod not in MODULES:
                return f"line {line}: import from '{'.' * node.level}{mod}' is not allowed"
            if any(a.name == "*" for a in node.names):
                return f"line {line}: star imports are not allowed"
        elif isinstance(node, ast.Global | ast.Nonlocal):
            return f"line {line}: global/nonlocal statements are not allowed"
        elif isinstance(
            node, ast.Await | ast.Yield | ast.YieldFrom | ast.AsyncWith | ast.AsyncFor
        ) or isinstance(node, ast.AsyncFunctionDef):
            return f"line {line}: generators and async code are not allowed"
        elif isinstance(node, ast.Match):
            return f"line {line}: match statements are not allowed"
        elif isinstance(node, ast.ClassDef):
            if node.keywords:
                return f"line {line}: class keywords (metaclass=...) are not allowed"
            if node.decorator_list:
                return f"line {line}: class decorators are not allowed"
        elif isinstance(node, ast.FunctionDef):
            for d in node.decorator_list:
                if not (isinstance(d, ast.Name) and d.id in DECORATORS):
                    return f"line {line}: only the decorators {', '.join(DECORATORS)} are allowed"
            if node.name.startswith("__") and node.name not in DUNDER_DEFS:
                return f"line {line}: defining '{node.name}' is not allowed"
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and "__" in node.value:
            return f"line {line}: string constants containing '__' are not allowed"
        elif isinstance(node, ast.Name) and node.id not in BUILTINS and node.id in dir(builtins):
            if isinstance(node.ctx, ast.Load) and node.id not in ("print",):
                return f"line {line}: use of '{node.id}' is not allowed"
            if node.id == "print":
                return f"line {line}: print is not available to controller code"
        elif isinstance(node, ast.Delete):
            return f"line {line}: del is not allowed"
    classes = [n for n in tree.body if isinstance(n, ast.ClassDef)]
    if len(classes) != 1:
        return f"expected exactly one class definition, found {len(classes)}"
    for n in tree.body:
        allowed = ast.Import | ast.ImportFrom | ast.ClassDef | ast.FunctionDef
        if isinstance(n, allowed) or _is_docstring(n):
            continue
        if isinstance(n, ast.Assign | ast.AnnAssign) and _is_constant(n.value):
            continue
        return (
            f"line {n.lineno}: only imports, constants, functions and one class may "
            "appear at module level"
        )
    return None


def _is_docstring(node) -> bool:
    return (
        isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Constant)
        and isinstance(node.value.value, str)
    )


def _is_constant(node) -> bool:
    """A constant expression: literals, names and attributes (``math.pi``), arithmetic
    and containers of them; no calls."""
    if node is None:
        return True
    if isinstance(node, ast.Constant | ast.Name):
        return True
    if isinstance(node, ast.Attribute):
        return _is_constant(node.value)
    if isinstance(node, ast.Tuple | ast.List | ast.Set):
        return all(_is_constant(e) for e in node.elts)
    if isinstance(node, ast.Dict):
        return all(_is_constant(k) and _is_constant(v) for k, v in zip(node.keys, node.values))
    if isinstance(node, ast.UnaryOp):
        return _is_constant(node.operand)
    if isinstance(node, ast.BinOp):
        return _is_constant(node.left) and _is_constant(node.right)
    return False


def check_source(source: str) -> CheckResult:
    """Static check of candidate source: structure, then the restricted compile."""
    if not isinstance(source, str) or not source.strip():
        return CheckResult(False, "empty source", "parse")
    if len(source) > MAX_SOURCE:
        return CheckResult(False, f"source longer than {MAX_SOURCE:,} characters", "parse")
    try:
        tree = ast.parse(source)
    except SyntaxError as e:
        return CheckResult(False, f"syntax error at line {e.lineno}: {e.msg}", "parse")
    problem = _structure(tree)
    if problem:
        return CheckResult(False, problem, "static")
    try:
        _compile(source)
    except SyntaxError as e:
        msg = e.args[0] if e.args else str(e)
        if isinstance(msg, tuple):
            msg = msg[0]
        return CheckResult(False, str(msg).replace("Line ", "line ", 1)[:300], "static")
    name = next(n.name for n in tree.body if isinstance(n, ast.ClassDef))
    return CheckResult(True, "", "static", name)


def _compile(source: str):
    """RestrictedPython's transformation (our policy), compiled here with
    ``dont_inherit=True``: RestrictedPython's own ``compile_restricted`` does not pass
    that flag on (9.0), so its module's ``from __future__ import annotations`` would
    turn the candidate's field annotations into strings."""
    tree = ast.parse(source, "<candidate>", "exec")
    errors: list[str] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SyntaxWarning)
        _Policy(errors, [], {}).visit(tree)
    if errors:
        raise SyntaxError(errors[0])
    ast.fix_missing_locations(tree)
    return compile(tree, "<candidate>", "exec", dont_inherit=True)


# --- loading -------------------------------------------------------------------------------

_INPLACE = {
    "+=": operator.iadd,
    "-=": operator.isub,
    "*=": operator.imul,
    "/=": operator.itruediv,
    "//=": operator.ifloordiv,
    "%=": operator.imod,
    "**=": operator.ipow,
    "&=": operator.iand,
    "|=": operator.ior,
    "^=": operator.ixor,
    "@=": operator.imatmul,
}


def _inplacevar(op, x, y):
    return _INPLACE[op](x, y)


def _write(obj):
    """Writes go to the candidate's own containers only: never an attribute."""
    if isinstance(obj, dict | list):
        return obj
    raise CapabilityError(f"controller code may not write to {type(obj).__name__} objects")


def _importer(namespaces: dict[str, Namespace]):
    tops: dict[str, Namespace] = {}

    def top(name: str) -> Namespace:
        """The namespace bound by ``import a.b.c``: ``a``, leading down to ``a.b.c``."""
        if name in tops:
            return tops[name]
        parts = name.split(".")
        ns = namespaces[name]
        for i in range(len(parts) - 1, 0, -1):
            parent = ".".join(parts[:i])
            if parent in namespaces:
                break  # jax.numpy: the jax namespace already links numpy
            ns = Namespace(parts[i - 1], {parts[i]: ns})
        else:
            i = 0
        out = namespaces[".".join(parts[:i])] if i else ns
        tops[name] = out
        return out

    def import_(name, globals=None, locals=None, fromlist=(), level=0):
        if level or name not in namespaces:
            raise ImportError(f"import of '{name}' is not allowed")
        return namespaces[name] if fromlist else top(name)

    return import_


def candidate_globals(candidate_classes: list) -> dict:
    """A fresh module namespace for candidate code: capabilities, builtins, guards."""
    namespaces = build_namespaces()
    safe = {n: getattr(builtins, n) for n in BUILTINS if hasattr(builtins, n)}
    safe["__build_class__"] = builtins.__build_class__
    safe["__import__"] = _importer(namespaces)
    return {
        "__builtins__": safe,
        "__name__": MODULE_NAME,
        "__metaclass__": type,  # RestrictedPython names it in every class statement
        "_getattr_": guarded_getattr_for(candidate_classes),
        "_getitem_": operator.getitem,
        "_getiter_": iter,
        "_write_": _write,
        "_inplacevar_": _inplacevar,
        "_unpack_sequence_": guarded_unpack_sequence,
        "_iter_unpack_sequence_": guarded_iter_unpack_sequence,
        "_apply_": lambda f, *a, **k: f(*a, **k),
    }


def load_controller_class(source: str):
    """Compile checked source with the guards and run it in a capability namespace;
    return its controller class (``SandboxError`` with the reason otherwise)."""
    from ..controllers import AbstractController

    static = check_source(source)
    if not static.ok:
        raise SandboxError(static.reason)
    classes: list = []
    namespace = candidate_globals(classes)
    from .. import _program_cache

    _program_cache.register_candidate(namespace, source)
    exec(_compile(source), namespace)
    found = [
        v
        for k, v in namespace.items()
        if not k.startswith("_")
        and isinstance(v, type)
        and issubclass(v, AbstractController)
        and v.__module__ == MODULE_NAME
    ]
    if len(found) != 1:
        raise SandboxError(
            f"the source must define exactly one AbstractController subclass, found {len(found)}"
        )
    cls = found[0]
    classes.append(cls)
    if not isinstance(cls.__dict__.get("default"), classmethod):
        raise SandboxError(f"{cls.__name__} must define a classmethod default(nominal)")
    return cls
