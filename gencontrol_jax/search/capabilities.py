"""What untrusted controller code can reach: one allow-list, enforced by construction.

Candidate source (from a language model, or a user) is compiled with RestrictedPython's
transformer (:mod:`gencontrol_jax.search.restricted`): every attribute read becomes a
call of :func:`guarded_getattr`, every subscript, iteration and write goes through a
guard, and names starting with ``_`` do not compile. The only objects the code starts
with are the ones listed here, handed over as :class:`Namespace` objects that hold
nothing but the allowed members (never the real modules), plus a few builtins.
Attribute access is then checked against the type of the object it is made on:

- a :class:`Namespace` (``jnp``, ``lax``, ``jax``, ``eqx``, ``math`` and the controller
  base): only its listed members;
- a JAX array or tracer: :data:`ARRAY_ATTRIBUTES` (shape, dtype, ``.at[...]``, ...);
- the candidate's own controller instance or class: its dataclass fields, the names its
  own class body defines, and the interface methods of :data:`INSTANCE_ATTRIBUTES`;
- a dict: ``get``, ``keys``, ``values``, ``items``; a :class:`Bound`: its fields;
- nothing else (functions, numbers, strings, exceptions, types: no attributes at all).

There is no file, process, network, reflection, host-callback or serialisation
capability to reach: it is not forbidden by name, it is simply not in the namespace.
Stores go to the candidate's own locals and containers only (``_write_`` refuses
attribute stores on anything). :data:`CAPABILITIES` is the single data structure the
checker, the loader and the prompts (:func:`rules_text`) are all built from.
"""

import types
from collections.abc import Mapping

# --- the allow-list ----------------------------------------------------------------------

JNP = (
    # elementwise math
    "abs",
    "absolute",
    "sign",
    "sqrt",
    "cbrt",
    "square",
    "exp",
    "expm1",
    "log",
    "log1p",
    "log2",
    "log10",
    "power",
    "sin",
    "cos",
    "tan",
    "arcsin",
    "arccos",
    "arctan",
    "arctan2",
    "sinh",
    "cosh",
    "tanh",
    "arcsinh",
    "arccosh",
    "arctanh",
    "hypot",
    "floor",
    "ceil",
    "round",
    "trunc",
    "mod",
    "fmod",
    "remainder",
    "reciprocal",
    "negative",
    "deg2rad",
    "rad2deg",
    "copysign",
    "sinc",
    "heaviside",
    # comparisons and selection
    "maximum",
    "minimum",
    "fmax",
    "fmin",
    "clip",
    "where",
    "select",
    "isfinite",
    "isnan",
    "isinf",
    "nan_to_num",
    "logical_and",
    "logical_or",
    "logical_not",
    "logical_xor",
    "greater",
    "greater_equal",
    "less",
    "less_equal",
    "equal",
    "not_equal",
    "all",
    "any",
    # reductions and linear algebra on small arrays
    "sum",
    "prod",
    "mean",
    "max",
    "min",
    "amax",
    "amin",
    "argmax",
    "argmin",
    "cumsum",
    "dot",
    "matmul",
    "inner",
    "outer",
    "cross",
    "einsum",
    "trace",
    "linspace",
    "arange",
    "interp",
    "polyval",
    "diff",
    "convolve",
    # construction and shape
    "asarray",
    "array",
    "zeros",
    "ones",
    "full",
    "zeros_like",
    "ones_like",
    "full_like",
    "eye",
    "identity",
    "stack",
    "concatenate",
    "polymul",
    "polyval",
    "convolve",
    "hstack",
    "vstack",
    "reshape",
    "ravel",
    "squeeze",
    "expand_dims",
    "atleast_1d",
    "broadcast_to",
    "transpose",
    "flip",
    "roll",
    "take",
    "diag",
    "triu",
    "tril",
    # types and constants
    "ndarray",
    "float32",
    "float64",
    "int32",
    "bool_",
    "result_type",
    "pi",
    "e",
    "inf",
    "nan",
)
LAX = (
    "cond",
    "select",
    "switch",
    "fori_loop",
    "scan",
    "while_loop",
    "clamp",
    "stop_gradient",
    "rsqrt",
    "erf",
    "erfc",
    "sign",
    "abs",
    "max",
    "min",
    "exp",
    "log",
    "tanh",
    "logistic",
    "dynamic_slice",
    "dynamic_update_slice",
    "integer_pow",
)
NN = ("relu", "sigmoid", "softplus", "tanh", "soft_sign", "hard_tanh", "silu", "gelu")
JAX = ("Array", "vmap", "grad", "value_and_grad", "jacfwd", "jacrev", "jvp")
EQX = ("Module", "field")
MATH = (
    "pi",
    "e",
    "tau",
    "inf",
    "nan",
    "sqrt",
    "exp",
    "log",
    "log10",
    "log2",
    "sin",
    "cos",
    "tan",
    "atan",
    "atan2",
    "asin",
    "acos",
    "sinh",
    "cosh",
    "tanh",
    "hypot",
    "floor",
    "ceil",
    "fabs",
    "copysign",
    "isfinite",
    "isnan",
    "radians",
    "degrees",
    "pow",
)
BASE = (
    "AbstractController",
    "AbstractContinuous",
    "Bound",
    "gain",
    "sat",
    "nominal_value",
    "conditional_integral",
    "boost_equivalent_duty",
    "topology_of",
    "polarity",
    "ideal_duty",
    "inductor_current",
    "right_half_plane_zero",
    "Topology",
    "Structure",
    "AbstractPlant",
    "AbstractConverter",
    "AbstractBoost",
    "AbstractBuck",
    "AbstractBuckBoost",
    "AbstractMotorDrive",
    "AbstractLTI",
    "DCMotor",
    "tustin_section",
    "section_step",
    "tustin_integral",
    "freeze_if_pushing",
    "linear_design_scales",
    "pid_transfer_functions",
)

# import path -> (namespace key, what the module's members are)
MODULES: dict[str, tuple[str, tuple[str, ...]]] = {
    "jax": ("jax", JAX),
    "jax.numpy": ("jnp", JNP),
    "jax.lax": ("lax", LAX),
    "jax.nn": ("nn", NN),
    "equinox": ("eqx", EQX),
    "math": ("math", MATH),
    "gencontrol_jax.controllers.base": ("base", BASE),
}
# sub-namespaces reachable as attributes (jax.numpy, jax.lax, jax.nn)
SUBMODULES = {"jax": {"numpy": "jax.numpy", "lax": "jax.lax", "nn": "jax.nn"}}

ARRAY_ATTRIBUTES = (
    "shape",
    "dtype",
    "ndim",
    "size",
    "T",
    "at",
    "astype",
    "reshape",
    "ravel",
    "squeeze",
    "sum",
    "mean",
    "max",
    "min",
    "prod",
    "clip",
    "real",
    "imag",
    "conj",
    "transpose",
    "dot",
    "any",
    "all",
    "argmax",
    "argmin",
    "round",
    "flatten",
    "item",
)
AT_ATTRIBUTES = ("set", "add", "multiply", "min", "max", "get")
DICT_ATTRIBUTES = ("get", "keys", "values", "items")
BOUND_ATTRIBUTES = ("low", "high", "log", "unit")
# the controller interface a candidate's own instance exposes beyond its own names
INSTANCE_ATTRIBUTES = ("bounds", "gains", "init_state", "default")
BUILTINS = (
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
    "NotImplementedError",
    "True",
    "False",
    "None",
)
DUNDER_DEFS = ("__call__", "__check_init__")  # the only special methods a class may define
DECORATORS = ("classmethod", "staticmethod", "property")

CAPABILITIES = {
    "modules": MODULES,
    "array_attributes": ARRAY_ATTRIBUTES,
    "at_attributes": AT_ATTRIBUTES,
    "dict_attributes": DICT_ATTRIBUTES,
    "bound_attributes": BOUND_ATTRIBUTES,
    "instance_attributes": INSTANCE_ATTRIBUTES,
    "builtins": BUILTINS,
    "dunder_defs": DUNDER_DEFS,
    "decorators": DECORATORS,
}


# --- namespaces: the only objects candidate code starts from -----------------------------


class Namespace:
    """An opaque, read-only bag of allowed members (what ``import jax.numpy as jnp`` gives
    candidate code). It holds the members themselves, not the module they came from."""

    __slots__ = ("_gc_members", "_gc_name")

    def __init__(self, name: str, members: Mapping[str, object]):
        object.__setattr__(self, "_gc_name", name)
        object.__setattr__(self, "_gc_members", types.MappingProxyType(dict(members)))

    def __getattr__(self, name):
        members = object.__getattribute__(self, "_gc_members")
        if name in members:
            return members[name]
        raise AttributeError(
            f"{object.__getattribute__(self, '_gc_name')}.{name} is not available to "
            "controller code"
        )

    def __setattr__(self, name, value):
        raise AttributeError("namespaces of controller code are read-only")

    def __delattr__(self, name):
        raise AttributeError("namespaces of controller code are read-only")

    def __repr__(self):
        return f"<{object.__getattribute__(self, '_gc_name')} for controller code>"

    def __reduce__(self):
        raise TypeError("namespaces of controller code cannot be pickled")


def _real(path: str):
    """The real module behind an allowed import path (trusted side only)."""
    import importlib

    return importlib.import_module(path)


def build_namespaces() -> dict[str, Namespace]:
    """``{import path: Namespace}`` for every allowed module, sub-namespaces linked."""
    out: dict[str, Namespace] = {}
    for path, (key, names) in MODULES.items():
        if path in SUBMODULES:
            continue
        module = _real(path)
        out[path] = Namespace(key, {n: getattr(module, n) for n in names if hasattr(module, n)})
    for path, subs in SUBMODULES.items():
        key, names = MODULES[path]
        module = _real(path)
        members = {n: getattr(module, n) for n in names if hasattr(module, n)}
        members.update({attr: out[target] for attr, target in subs.items()})
        out[path] = Namespace(key, members)
    return out


# --- the attribute guard -----------------------------------------------------------------


class CapabilityError(AttributeError):
    """An attribute the allow-list does not grant."""


def guarded_getattr_for(candidate_classes: list):
    """The ``_getattr_`` of one candidate: ``candidate_classes`` is filled with the
    candidate's own classes as they are defined (their instances and the classes
    themselves expose their own names)."""
    import jax

    from ..controllers.base import AbstractController, Bound, Structure, Topology

    interface = set(INSTANCE_ATTRIBUTES)
    enums = (Structure, Topology)  # their members (plain string values) only
    array_types = (jax.Array,)

    def own_names(cls) -> set[str]:
        names = set()
        for c in cls.__mro__:
            if c in candidate_classes:
                names.update(n for n in vars(c) if not n.startswith("_"))
                names.update(getattr(c, "__annotations__", {}))
        return names

    def getattr_(obj, name, *default):
        if not isinstance(name, str) or name.startswith("_"):
            raise CapabilityError(f"attribute {name!r} is not available to controller code")
        if isinstance(obj, Namespace):
            return getattr(obj, name, *default)
        if isinstance(obj, array_types) or _is_tracer(obj):
            if name in ARRAY_ATTRIBUTES:
                return getattr(obj, name)
        elif type(obj).__name__ == "_IndexUpdateHelper" or type(obj).__name__ == (
            "_IndexUpdateRef"
        ):
            if name in AT_ATTRIBUTES:
                return getattr(obj, name)
        elif isinstance(obj, dict):
            if name in DICT_ATTRIBUTES:
                return getattr(obj, name)
        elif isinstance(obj, Bound):
            if name in BOUND_ATTRIBUTES:
                return getattr(obj, name)
        elif any(obj is e for e in enums):
            if name in obj.__members__:
                return obj[name]
        elif isinstance(obj, type) and obj in candidate_classes:
            if name in own_names(obj) or name in interface:
                return getattr(obj, name)
        elif isinstance(obj, AbstractController) and type(obj) in candidate_classes:
            if name in own_names(type(obj)) or name in interface:
                return getattr(obj, name)
        raise CapabilityError(f"{type(obj).__name__}.{name} is not available to controller code")

    return getattr_


def _is_tracer(obj) -> bool:
    from jax.core import Tracer

    return isinstance(obj, Tracer)


# --- the rules, as the prompts state them ------------------------------------------------


def rules_text() -> str:
    """The exact rules of controller code, generated from :data:`CAPABILITIES`."""
    from ..controllers.base import Structure, Topology

    def names(xs):
        return ", ".join(x for x in xs)

    lines = [
        "Rules for controller code (enforced; anything else is rejected or fails at run time):",
        "- Imports: only " + ", ".join(f"`{p}`" for p in MODULES) + ".",
    ]
    for path, (_key, members) in MODULES.items():
        lines.append(f"- `{path}` provides: {names(members)}.")
    lines += [
        "- Module level: imports, constants, pure helper functions and one controller class "
        "(a subclass of AbstractController); no other statements.",
        "- No names or attributes starting with `_`, except the methods "
        + " and ".join(f"`{d}`" for d in DUNDER_DEFS)
        + "; no string literal containing `__`.",
        "- Builtins: " + names(BUILTINS) + ". Nothing else (no open, exec, eval, getattr, "
        "type, super, print, input, globals, ...).",
        "- Attributes of arrays: "
        + names(ARRAY_ATTRIBUTES)
        + "; of `x.at[i]`: "
        + names(AT_ATTRIBUTES)
        + "; of dicts: "
        + names(DICT_ATTRIBUTES)
        + "; of a Bound: "
        + names(BOUND_ATTRIBUTES)
        + "; of `Topology` and `Structure`: their members ("
        + ", ".join(f"`Topology.{m}`" for m in Topology.__members__)
        + ", "
        + ", ".join(f"`Structure.{m}`" for m in Structure.__members__)
        + "); of your own controller: its fields, the methods and "
        "constants its class defines, and " + names(INSTANCE_ATTRIBUTES) + ".",
        "- Decorators: " + names(DECORATORS) + " only; no metaclass or class keywords; no "
        "`global`, `nonlocal`, `yield`, `async`, `match`, attribute assignment or `del` of "
        "attributes.",
        "- The law must be pure JAX: no host callbacks, printing, files or randomness.",
        "- Declare the plant family the controller is written for as a class attribute, "
        "`family = AbstractConverter` (or `AbstractBoost`, `AbstractBuck`, "
        "`AbstractBuckBoost`, `AbstractMotorDrive`, `AbstractLTI`, `DCMotor`; a tuple for "
        "several); without it the controller claims every plant. A controller written for "
        "another family is rejected before it runs. Converter feed-forward comes from "
        "`topology_of(nominal)` with `ideal_duty`, `inductor_current` and `polarity`.",
    ]
    return "\n".join(lines)
