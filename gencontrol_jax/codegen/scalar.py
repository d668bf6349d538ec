"""A jaxpr as a straight-line program of scalar operations.

Every array is split into its elements; an element is either a constant (a numpy scalar
of the array's dtype) or a :class:`Sym`, a scalar computed at run time. The interpreter
walks the jaxpr once:

- an equation whose inputs are all constants is evaluated by JAX itself (the primitive
  bound on concrete arrays), so the folded numbers are the ones the JAX controller uses;
  this folds everything that depends only on the gains and the control period (Tustin
  coefficients, state-space matrices, the pivots of a small solve);
- element-wise primitives become one scalar operation per element, folded where all of
  that element's operands are constants;
- data movement (broadcast, reshape, slice, concatenate, gather with constant indices,
  ...) moves elements and emits nothing: JAX runs the primitive on element indices;
- reductions and ``dot_general`` become sums of products; ``jit``, ``custom_jvp_call``,
  ``custom_vjp_call`` and other calls are inlined; ``cond`` with a constant index takes
  its branch (otherwise every branch is computed and selected); ``scan`` and ``while``
  with a constant trip count are unrolled.

Anything else raises :class:`UnsupportedPrimitive` naming the primitive. A few exact
simplifications keep the program short: ``x * 1``, ``x + 0``, ``x - 0``, ``x / 1``, a
select with a constant predicate, and ``x * 0 = 0`` (exact for finite ``x``); repeated
operations are shared.
"""

import dataclasses
from collections.abc import Sequence

import jax.extend.core as jcore
import jax.numpy as jnp
import numpy as np

MAX_UNROLL = 4096  # iterations of one scan / while loop


class UnsupportedPrimitive(ValueError):
    """The controller uses a primitive (or a use of one) that the C export does not cover."""


@dataclasses.dataclass(frozen=True, eq=False)
class Sym:
    """A scalar known only at run time: a C variable ``name`` of ``dtype``."""

    name: str
    dtype: np.dtype


@dataclasses.dataclass(frozen=True)
class Op:
    """``out = op(*args)``; ``args`` are :class:`Sym` or numpy scalars."""

    out: Sym
    op: str
    args: tuple


# op name -> category (for the operation count)
CATEGORIES = {
    "arithmetic": ("add", "sub", "mul", "div", "rem", "neg"),
    "comparison": tuple("lt le gt ge eq ne and or xor not is_finite".split()),
    "select": ("select",),
    "min/max/abs/sign": ("max", "min", "abs", "sign"),
    "math function": tuple(
        (
            "sqrt rsqrt cbrt exp exp2 expm1 log log1p tanh logistic sin cos tan asin acos atan "
            "sinh cosh asinh acosh atanh atan2 pow floor ceil round_away round_even erf nextafter"
        ).split()
    ),
    "conversion": ("convert",),
}
CATEGORY_OF = {op: cat for cat, ops in CATEGORIES.items() for op in ops}

_COMMUTATIVE = {"add", "mul", "max", "min", "eq", "ne", "and", "or", "xor"}


def is_const(item) -> bool:
    return not isinstance(item, Sym)


def _key(item):
    if isinstance(item, Sym):
        return item.name
    a = np.asarray(item)
    return ("c", a.dtype.str, a.tobytes())


def _numpy_fold(op, args, dtype):
    """Exact IEEE results of the basic operations on numpy scalars (None: not folded)."""
    a = [np.asarray(x) for x in args]
    with np.errstate(all="ignore"):
        if op == "select":
            index = int(a[0])
            return a[1 + min(max(index, 0), len(a) - 2)].astype(dtype)[()]
        fn = {
            "add": np.add,
            "sub": np.subtract,
            "mul": np.multiply,
            "div": np.divide if np.dtype(dtype).kind == "f" else None,
            "max": np.maximum,
            "min": np.minimum,
            "neg": np.negative,
            "abs": np.abs,
            "lt": np.less,
            "le": np.less_equal,
            "gt": np.greater,
            "ge": np.greater_equal,
            "eq": np.equal,
            "ne": np.not_equal,
            "and": np.logical_and if np.dtype(dtype) == bool else np.bitwise_and,
            "or": np.logical_or if np.dtype(dtype) == bool else np.bitwise_or,
            "not": np.logical_not if np.dtype(dtype) == bool else np.invert,
            "convert": lambda x: x,
        }.get(op)
        if fn is None:
            return None
        return np.asarray(fn(*a)).astype(dtype)[()]


class Program:
    """Scalar operations in order; :meth:`emit` simplifies, folds and shares them."""

    def __init__(self):
        self.ops: list[Op] = []
        self._shared: dict = {}

    def emit(self, op: str, args: Sequence, dtype) -> object:
        dtype = np.dtype(dtype)
        args = tuple(args)
        simple = _simplify(op, args, dtype)
        if simple is not None:
            return simple
        if all(is_const(a) for a in args):
            folded = _numpy_fold(op, args, dtype)
            if folded is not None:
                return folded
        keys = [_key(a) for a in args]
        if op in _COMMUTATIVE:
            keys = sorted(keys, key=repr)
        key = (op, tuple(keys), dtype.str)
        if key in self._shared:
            return self._shared[key]
        out = Sym(f"t{len(self.ops)}", dtype)
        self.ops.append(Op(out, op, args))
        self._shared[key] = out
        return out

    def live(self, outputs: Sequence) -> list[Op]:
        """The operations the ``outputs`` (items) depend on, in order."""
        need = {o.name for o in outputs if isinstance(o, Sym)}
        kept = []
        for op in reversed(self.ops):
            if op.out.name in need:
                kept.append(op)
                need.update(a.name for a in op.args if isinstance(a, Sym))
        return kept[::-1]


def op_counts(ops: Sequence[Op]) -> dict[str, int]:
    """Operations by category (every category present, zeros included)."""
    counts = dict.fromkeys(CATEGORIES, 0)
    for op in ops:
        counts[CATEGORY_OF[op.op]] += 1
    return counts


def _same(a, b) -> bool:
    return _key(a) == _key(b)


def _is(item, value) -> bool:
    return is_const(item) and np.asarray(item).dtype.kind in "fiub" and item == value


def _simplify(op, args, dtype):
    """An exact shortcut for ``op(*args)`` (None: none applies)."""
    if op == "select":
        pred, cases = args[0], args[1:]
        if is_const(pred):
            return cases[min(max(int(pred), 0), len(cases) - 1)]
        if all(_same(c, cases[0]) for c in cases[1:]):
            return cases[0]
        return None
    if len(args) != 2:
        if op == "convert" and not is_const(args[0]):
            src = args[0].dtype
            if src.kind == dtype.kind or (src.kind in "iu" and dtype.kind in "iu"):
                return args[0]  # one C type per kind
        return None
    a, b = args
    zero = np.zeros((), dtype)[()]
    if op == "add":
        if _is(b, 0):
            return a
        if _is(a, 0):
            return b
    elif op == "sub":
        if _is(b, 0):
            return a
    elif op == "mul" and dtype.kind in "fiu":
        for x, y in ((a, b), (b, a)):
            if _is(y, 1):
                return x
            if _is(y, 0) and not is_const(x):
                return zero  # exact for finite x
    elif op == "div" and _is(b, 1):
        return a
    elif op in ("max", "min") and _same(a, b):
        return a
    elif op in ("and", "or") and dtype.kind == "b":
        for x, y in ((a, b), (b, a)):
            if is_const(y):
                return (y if bool(y) else x) if op == "or" else (x if bool(y) else y)
    return None


# --- values: numeric arrays (all constant) or object arrays of items --------------------


def _obj(v: np.ndarray) -> np.ndarray:
    if v.dtype == object:
        return v
    out = np.empty(v.shape, object)
    for idx in np.ndindex(v.shape):
        out[idx] = v[idx]
    return out


def _normal(v: np.ndarray, dtype) -> np.ndarray:
    """A numeric array when no element is symbolic."""
    if v.dtype != object:
        return v
    if any(isinstance(x, Sym) for x in v.flat):
        return v
    out = np.empty(v.shape, dtype)
    for idx in np.ndindex(v.shape):
        out[idx] = v[idx]
    return out


def element_name(name: str, idx: tuple[int, ...]) -> str:
    """The symbol of element ``idx`` of input ``name``: ``name__i__j`` (a double
    underscore, which :func:`~.trace.c_identifier` never produces)."""
    return name + "".join(f"__{i}" for i in idx)


def symbols(shape, dtype, name: str) -> np.ndarray:
    """An input array of symbols ``name`` (scalar) or ``name__i__j`` (elements)."""
    out = np.empty(shape, object)
    for idx in np.ndindex(shape):
        out[idx] = Sym(element_name(name, idx), np.dtype(dtype))
    return out


def _bind(eqn, args):
    out = eqn.primitive.bind(*[jnp.asarray(a) for a in args], **eqn.params)
    return list(out) if eqn.primitive.multiple_results else [out]


def _where(eqn) -> str:
    try:
        from jax._src import source_info_util

        return f" at {source_info_util.summarize(eqn.source_info)}"
    except Exception:  # a private helper; the message works without it
        return ""


def _unsupported(eqn, why: str = "") -> UnsupportedPrimitive:
    return UnsupportedPrimitive(
        f"C export does not cover the primitive '{eqn.primitive.name}'{why}{_where(eqn)}; "
        f"covered: {', '.join(sorted(COVERED))}"
    )


# --- element-wise primitives ------------------------------------------------------------

_UNARY = {
    name: name
    for name in (
        "neg abs sign sqrt rsqrt cbrt exp exp2 expm1 log log1p tanh logistic sin cos tan asin "
        "acos atan sinh cosh asinh acosh atanh floor ceil is_finite not erf"
    ).split()
}
_BINARY = {
    name: name
    for name in (
        "add sub mul div rem max min pow atan2 nextafter eq ne lt le gt ge and or xor"
    ).split()
}
_BINARY["add_any"] = "add"


def _integer_pow(prog, x, y, dtype):
    """``x ** y`` by repeated squaring, in the order JAX's own lowering multiplies."""
    if y == 0:
        return np.ones((), dtype)[()]
    n, acc = abs(y), None
    while n > 0:
        if n & 1:
            acc = x if acc is None else prog.emit("mul", (acc, x), dtype)
        n >>= 1
        if n > 0:
            x = prog.emit("mul", (x, x), dtype)
    return prog.emit("div", (np.ones((), dtype)[()], acc), dtype) if y < 0 else acc


def _element(prog, eqn, items, dtype):
    name, p = eqn.primitive.name, eqn.params
    if name in _UNARY:
        return prog.emit(_UNARY[name], items, dtype)
    if name in _BINARY:
        return prog.emit(_BINARY[name], items, dtype)
    if name == "integer_pow":
        return _integer_pow(prog, items[0], int(p["y"]), dtype)
    if name == "square":
        return prog.emit("mul", (items[0], items[0]), dtype)
    if name == "select_n":
        return prog.emit("select", items, dtype)
    if name == "convert_element_type":
        return prog.emit("convert", items, dtype)
    if name == "clamp":  # clamp(lo, x, hi) = min(max(x, lo), hi)
        lo, x, hi = items
        return prog.emit("min", (prog.emit("max", (x, lo), dtype), hi), dtype)
    if name == "round":
        method = int(getattr(p.get("rounding_method"), "value", p.get("rounding_method", 0)))
        return prog.emit("round_even" if method == 1 else "round_away", items, dtype)
    raise _unsupported(eqn)


_ELEMENTWISE = (
    set(_UNARY)
    | set(_BINARY)
    | {"integer_pow", "square", "select_n", "convert_element_type", "clamp", "round"}
)


def _elementwise(prog, eqn, vals):
    aval = eqn.outvars[0].aval
    dtype, shape = np.dtype(aval.dtype), tuple(aval.shape)
    ins = [np.broadcast_to(_obj(v), shape) for v in vals]
    in_dtypes = [np.dtype(v.aval.dtype) for v in eqn.invars]
    out = np.empty(shape, object)
    const_at = [
        idx for idx in np.ndindex(shape) if all(is_const(a[idx]) for a in ins)
    ]  # elements JAX folds itself
    if const_at:
        filled = []
        for a, dt in zip(ins, in_dtypes):
            f = np.ones(shape, dt)
            for idx in const_at:
                f[idx] = a[idx]
            filled.append(f)
        folded = np.asarray(_bind(eqn, filled)[0])
        for idx in const_at:
            out[idx] = folded[idx]
    for idx in np.ndindex(shape):
        if out[idx] is None:
            out[idx] = _element(prog, eqn, [a[idx] for a in ins], dtype)
    return [out]


# --- data movement: JAX moves element indices -------------------------------------------

_DATA_OPERANDS = {
    "broadcast_in_dim": (0,),
    "reshape": (0,),
    "squeeze": (0,),
    "expand_dims": (0,),
    "transpose": (0,),
    "slice": (0,),
    "rev": (0,),
    "pad": (0, 1),
    "gather": (0,),
    "dynamic_slice": (0,),
    "dynamic_update_slice": (0, 1),
    "scatter": (0, 2),
    "split": (0,),
    "copy": (0,),
    "copy_p": (0,),
    "tile": (0,),
    "unstack": (0,),
    "stack": None,  # every operand
    "concatenate": None,
    "optimization_barrier": None,
}


def _movement(prog, eqn, vals):
    data = _DATA_OPERANDS[eqn.primitive.name]
    if sum(v.size for i, v in enumerate(vals) if data is None or i in data) >= 2**24:
        raise _unsupported(eqn, " on more than 2**24 elements")
    items, args, offset = [], [], 0
    for i, v in enumerate(vals):
        if data is None or i in data:
            # float ids (exact below 2**24): a gather's fill value comes back as NaN
            args.append(np.arange(offset, offset + v.size, dtype=np.float32).reshape(v.shape))
            items.extend(_obj(v).reshape(-1))
            offset += v.size
        elif v.dtype == object:
            raise _unsupported(eqn, " with indices known only at run time")
        else:
            args.append(v)
    outs = []
    for ids in _bind(eqn, args):
        ids = np.asarray(ids)
        if ids.size and not (np.all(np.isfinite(ids)) and ids.min() >= 0 and ids.max() < offset):
            raise _unsupported(eqn, " reading outside its operand (fill values)")
        out = np.empty(ids.shape, object)
        for idx in np.ndindex(ids.shape):
            out[idx] = items[int(ids[idx])]
        outs.append(out)
    return outs


# --- reductions and dot_general ---------------------------------------------------------

_REDUCE = {
    "reduce_sum": ("add", 0),
    "reduce_prod": ("mul", 1),
    "reduce_max": ("max", -np.inf),
    "reduce_min": ("min", np.inf),
    "reduce_and": ("and", True),
    "reduce_or": ("or", False),
    "reduce_xor": ("xor", False),
}


def _reduce(prog, eqn, vals):
    op, identity = _REDUCE[eqn.primitive.name]
    dtype = np.dtype(eqn.outvars[0].aval.dtype)
    v = _obj(vals[0])
    axes = tuple(int(a) for a in eqn.params["axes"])
    keep = [a for a in range(v.ndim) if a not in axes]
    moved = np.transpose(v, keep + list(axes))
    out_shape = moved.shape[: len(keep)]
    flat = moved.reshape((*out_shape, -1))
    out = np.empty(out_shape, object)
    for idx in np.ndindex(out_shape):
        row = list(flat[idx])
        acc = row[0] if row else np.asarray(identity, dtype)[()]
        for x in row[1:]:
            acc = prog.emit(op, (acc, x), dtype)
        out[idx] = acc
    return [out]


def _dot_general(prog, eqn, vals):
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    lc, rc, lb, rb = (list(map(int, d)) for d in (lc, rc, lb, rb))
    dtype = np.dtype(eqn.outvars[0].aval.dtype)
    lhs, rhs = _obj(vals[0]), _obj(vals[1])
    lf = [d for d in range(lhs.ndim) if d not in lc + lb]
    rf = [d for d in range(rhs.ndim) if d not in rc + rb]
    batch = [lhs.shape[d] for d in lb]
    lf_shape, rf_shape = [lhs.shape[d] for d in lf], [rhs.shape[d] for d in rf]
    k = int(np.prod([lhs.shape[d] for d in lc], dtype=int))
    nb, m, n = (int(np.prod(s, dtype=int)) for s in (batch, lf_shape, rf_shape))
    lm = np.transpose(lhs, lb + lf + lc).reshape(nb, m, k)
    rm = np.transpose(rhs, rb + rf + rc).reshape(nb, n, k)
    out = np.empty((nb, m, n), object)
    for b in range(nb):
        for i in range(m):
            for j in range(n):
                acc = np.zeros((), dtype)[()]
                for q in range(k):
                    acc = prog.emit(
                        "add", (acc, prog.emit("mul", (lm[b, i, q], rm[b, j, q]), dtype)), dtype
                    )
                out[b, i, j] = acc
    return [out.reshape(batch + lf_shape + rf_shape)]


# --- calls and control flow -------------------------------------------------------------

_CALLS = {
    "jit": "jaxpr",
    "pjit": "jaxpr",
    "closed_call": "call_jaxpr",
    "core_call": "call_jaxpr",
    "custom_jvp_call": "call_jaxpr",
    "custom_vjp_call": "call_jaxpr",
    "custom_vjp_call_jaxpr": "fun_jaxpr",
    "remat": "jaxpr",
    "checkpoint": "jaxpr",
    "named_call": "call_jaxpr",
    "composite": "jaxpr",
}


def _call(prog, jaxpr, args):
    if isinstance(jaxpr, jcore.ClosedJaxpr):
        return run_jaxpr(prog, jaxpr.jaxpr, jaxpr.consts, args)
    return run_jaxpr(prog, jaxpr, [], args)


def _stack(values, dtype):
    if all(v.dtype != object for v in values):
        return np.stack(values)
    return _normal(np.stack([_obj(v) for v in values]), dtype)


def _control(prog, eqn, vals):
    name, p = eqn.primitive.name, eqn.params
    if name in _CALLS:
        return _call(prog, p[_CALLS[name]], vals)
    if name == "cond":
        index, ops = vals[0], vals[1:]
        branches = p["branches"]
        if index.dtype != object:
            i = min(max(int(index), 0), len(branches) - 1)
            return _call(prog, branches[i], ops)
        results = [_call(prog, b, ops) for b in branches]
        outs = []
        for k, var in enumerate(eqn.outvars):
            dtype = np.dtype(var.aval.dtype)
            cases = [np.broadcast_to(_obj(r[k]), var.aval.shape) for r in results]
            out = np.empty(var.aval.shape, object)
            for idx in np.ndindex(out.shape):
                out[idx] = prog.emit("select", (index[()], *[c[idx] for c in cases]), dtype)
            outs.append(out)
        return outs
    if name == "scan":
        n_consts, n_carry, length = p["num_consts"], p["num_carry"], int(p["length"])
        if length > MAX_UNROLL:
            raise _unsupported(eqn, f" over {length} iterations (unrolled up to {MAX_UNROLL})")
        consts, rest = vals[:n_consts], vals[n_consts:]
        carry, xs = rest[:n_carry], rest[n_carry:]
        ys = []
        order = range(length - 1, -1, -1) if p["reverse"] else range(length)
        for i in order:
            outs = _call(prog, p["jaxpr"], [*consts, *carry, *[x[i] for x in xs]])
            carry, y = outs[:n_carry], outs[n_carry:]
            ys.append(y)
        if p["reverse"]:
            ys = ys[::-1]
        y_vars = eqn.outvars[n_carry:]
        stacked = [
            _stack([y[k] for y in ys], var.aval.dtype)
            if ys
            else np.zeros(var.aval.shape, var.aval.dtype)
            for k, var in enumerate(y_vars)
        ]
        return [*carry, *stacked]
    if name == "while":
        nc, nb = p["cond_nconsts"], p["body_nconsts"]
        cconsts, bconsts, carry = vals[:nc], vals[nc : nc + nb], vals[nc + nb :]
        for _ in range(MAX_UNROLL + 1):
            (go,) = _call(prog, p["cond_jaxpr"], [*cconsts, *carry])
            if go.dtype == object:
                raise _unsupported(eqn, " whose trip count is known only at run time")
            if not bool(go):
                return carry
            carry = _call(prog, p["body_jaxpr"], [*bconsts, *carry])
        raise _unsupported(eqn, f" running over {MAX_UNROLL} iterations")
    raise _unsupported(eqn)


_CONTROL = set(_CALLS) | {"cond", "scan", "while"}
_CONST_ONLY = {"iota", "argmax", "argmin", "random_bits", "random_seed", "random_wrap"}
COVERED = _ELEMENTWISE | set(_DATA_OPERANDS) | set(_REDUCE) | {"dot_general"} | _CONTROL


def _literal(v) -> np.ndarray:
    return np.asarray(v.val, dtype=v.aval.dtype)


def run_jaxpr(prog: Program, jaxpr, consts, args) -> list[np.ndarray]:
    """Interpret ``jaxpr`` on ``args`` (numeric or object arrays); returns the outputs."""
    env = {}

    def read(v):
        return _literal(v) if isinstance(v, jcore.Literal) else env[v]

    for var, c in zip(jaxpr.constvars, consts):
        env[var] = np.asarray(c)
    for var, a in zip(jaxpr.invars, args):
        env[var] = a if isinstance(a, np.ndarray) else np.asarray(a)
    for eqn in jaxpr.eqns:
        vals = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if all(v.dtype != object for v in vals):
            outs = [np.asarray(o) for o in _bind(eqn, vals)]  # JAX folds it
        elif name in _ELEMENTWISE:
            outs = _elementwise(prog, eqn, vals)
        elif name in _DATA_OPERANDS:
            outs = _movement(prog, eqn, vals)
        elif name in _REDUCE:
            outs = _reduce(prog, eqn, vals)
        elif name == "dot_general":
            outs = _dot_general(prog, eqn, vals)
        elif name in _CONTROL:
            outs = _control(prog, eqn, vals)
        elif name in _CONST_ONLY:
            raise _unsupported(eqn, " on values known only at run time")
        else:
            raise _unsupported(eqn)
        for var, out in zip(eqn.outvars, outs):
            if not isinstance(var, jcore.DropVar):
                env[var] = _normal(out, var.aval.dtype)
    return [read(v) for v in jaxpr.outvars]


def run_closed(prog: Program, closed: jcore.ClosedJaxpr, args) -> list[np.ndarray]:
    return run_jaxpr(prog, closed.jaxpr, closed.consts, args)
