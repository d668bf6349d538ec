"""A controller as two jaxprs: ``init_state`` and one control period, gains folded in.

The controller's gains are concrete arrays closed over by the traced functions, so they
become constants of the jaxprs; the control period ``dt`` is the scenario's (a Python
float, as the simulator passes it). The measurement dict, the reference and the state
leaves are the jaxprs' inputs, flattened in a fixed order that the C layer names.
"""

import dataclasses
import keyword
import re
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..controllers.base import AbstractController, nominal_value
from .scalar import Op, Program, run_closed, symbols

MAX_LEAF_SIZE = 256  # values in one state leaf (a C array of fixed size)

# C99 keywords and names the generated file uses itself; a state leaf or measurement
# with one of these names gets the suffix _c
_RESERVED = frozenset(
    "auto break case char const continue default do double else enum extern float for goto "
    "if inline int long register restrict return short signed sizeof static struct switch "
    "typedef union unsigned void volatile while _Bool _Complex _Imaginary ref state meas "
    "INFINITY NAN".split()
)


@dataclasses.dataclass(frozen=True)
class Leaf:
    """One leaf of the controller state: its pytree ``path`` (as written in the
    controller, e.g. ``"K"`` or ``"xc"``), a C identifier, shape and dtype."""

    path: str
    c_name: str
    shape: tuple[int, ...]
    dtype: np.dtype

    @property
    def size(self) -> int:
        return int(np.prod(self.shape, dtype=int))


@dataclasses.dataclass(frozen=True)
class ControllerTrace:
    """``init``: ``(meas..., ref) -> state leaves``; ``step``: ``(meas..., ref, state
    leaves...) -> (u, state leaves...)``, both ``ClosedJaxpr`` with the gains as consts."""

    class_name: str
    measurements: tuple[str, ...]
    state: tuple[Leaf, ...]
    init: jax.extend.core.ClosedJaxpr
    step: jax.extend.core.ClosedJaxpr
    dt: float
    dtype: np.dtype


def c_identifier(text: str, taken: set[str]) -> str:
    """A C identifier for ``text`` (any string, possibly from untrusted source): ASCII
    word characters only, no double underscore, not a keyword, not starting with a digit,
    unique within ``taken``."""
    name = re.sub(r"_+", "_", re.sub(r"\W", "_", str(text), flags=re.ASCII)).strip("_") or "x"
    if name[0].isdigit():
        name = "x" + name
    name = name[:48]
    if name in _RESERVED or keyword.iskeyword(name):
        name += "_c"
    base, i = name, 2
    while name in taken:
        name, i = f"{base}_{i}", i + 1
    taken.add(name)
    return name


def _path_text(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return ".".join(parts) or "state"


class _Reads(dict):
    """A measurement dict that records the names a controller reads."""

    def __init__(self, dtype):
        super().__init__()
        self.dtype = dtype

    def __missing__(self, key):
        value = jnp.zeros((), self.dtype)
        self[key] = value
        return value


def measurements_read(controller: AbstractController, dt: float) -> tuple[str, ...]:
    """The measurement names ``controller`` reads in ``init_state`` and one period."""
    f = jnp.result_type(float)
    reads = _Reads(f)
    ref = jax.ShapeDtypeStruct((), f)

    def both(r):
        state = controller.init_state(reads, r)
        return controller(reads, r, state, dt)

    jax.eval_shape(both, ref)
    return tuple(reads) or ("y",)


def measurement_names(plant, scenario) -> tuple[str, ...]:
    """The names ``plant.measure`` gives at the start of ``scenario`` (the C struct's
    fields)."""
    from ..simulation import initial_state

    _, w0 = scenario.signals(0)
    return tuple(plant.measure(initial_state(plant, scenario), w0))


def trace_controller(
    controller: AbstractController,
    nominal: dict,
    *,
    measurements: Sequence[str] | None = None,
) -> ControllerTrace:
    """Trace ``controller.init_state`` and ``controller.__call__`` at the control period
    ``nominal["control_period"]``.

    ``measurements``: the plant's measurement names (the fields of the C measurement
    struct); default: the names the controller reads.
    """
    if not isinstance(controller, AbstractController):
        raise TypeError(f"C export: expected an AbstractController, got {type(controller)}")
    owner = type(controller).__name__
    dt = nominal_value(nominal, "control_period", "C export")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"C export: control_period must be > 0 s, got {dt}")
    f = jnp.result_type(float)
    names = tuple(measurements) if measurements is not None else measurements_read(controller, dt)
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"C export: measurement names must be distinct and given, got {names}")
    scalar = jax.ShapeDtypeStruct((), f)
    n_meas = len(names)

    def meas_of(args):
        return dict(zip(names, args[:n_meas]))

    def init_flat(*args):
        return jax.tree.leaves(controller.init_state(meas_of(args), args[n_meas]))

    shapes = jax.eval_shape(
        lambda *a: controller.init_state(meas_of(a), a[n_meas]), *([scalar] * (n_meas + 1))
    )
    with_path, treedef = jax.tree_util.tree_flatten_with_path(shapes)
    taken: set[str] = set()
    leaves = []
    for path, aval in with_path:
        text = _path_text(path)
        if not hasattr(aval, "shape"):
            raise ValueError(f"C export: {owner}'s state leaf '{text}' is not an array")
        dtype = np.dtype(aval.dtype)
        if dtype.kind not in "fiub":
            raise ValueError(f"C export: {owner}'s state leaf '{text}' has dtype {dtype}")
        shape = tuple(int(d) for d in aval.shape)
        if len(shape) > 2 or int(np.prod(shape, dtype=int)) > MAX_LEAF_SIZE:
            raise ValueError(
                f"C export: {owner}'s state leaf '{text}' has shape {shape}; the C state "
                f"keeps scalars and small fixed arrays (at most 2-D, {MAX_LEAF_SIZE} values)"
            )
        leaves.append(Leaf(text, c_identifier(text, taken), shape, dtype))

    def step_flat(*args):
        state = jax.tree.unflatten(treedef, args[n_meas + 1 :])
        u, new_state = controller(meas_of(args), args[n_meas], state, dt)
        new_leaves, new_def = jax.tree.flatten(new_state)
        if new_def != treedef:
            raise ValueError(
                f"C export: {owner}.__call__ returns a state of another structure than "
                f"init_state ({new_def} vs {treedef})"
            )
        u = jnp.asarray(u)
        if u.size != 1:
            raise ValueError(f"C export: {owner}'s command must be a scalar, got shape {u.shape}")
        return [jnp.reshape(u, ()).astype(f), *new_leaves]

    state_args = [jax.ShapeDtypeStruct(leaf.shape, leaf.dtype) for leaf in leaves]
    init = jax.make_jaxpr(init_flat)(*([scalar] * (n_meas + 1)))
    step = jax.make_jaxpr(step_flat)(*([scalar] * (n_meas + 1)), *state_args)
    for leaf, var in zip(leaves, step.jaxpr.outvars[1:]):
        if tuple(var.aval.shape) != leaf.shape or np.dtype(var.aval.dtype) != leaf.dtype:
            raise ValueError(
                f"C export: {owner}'s state leaf '{leaf.path}' changes from "
                f"{leaf.dtype}{list(leaf.shape)} to {var.aval.dtype}{list(var.aval.shape)}"
            )
    return ControllerTrace(owner, names, tuple(leaves), init, step, float(dt), np.dtype(f))


@dataclasses.dataclass(frozen=True)
class Lowered:
    """A traced controller as two scalar programs (see :mod:`.scalar`).

    Inputs are the symbols ``m_<field>`` (measurements, ``fields`` are their C
    identifiers), ``ref`` and ``s_<leaf>`` (``s_<leaf>__i__j`` for array elements).
    """

    trace: ControllerTrace
    fields: tuple[str, ...]
    init: Program
    init_state: tuple[np.ndarray, ...]
    step: Program
    command: object
    step_state: tuple[np.ndarray, ...]

    def init_ops(self) -> list[Op]:
        return self.init.live([x for leaf in self.init_state for x in leaf.flat])

    def step_ops(self) -> list[Op]:
        return self.step.live([self.command, *(x for leaf in self.step_state for x in leaf.flat)])


def lower(trace: ControllerTrace) -> Lowered:
    """Interpret both jaxprs on symbolic inputs (gains and ``dt`` fold away)."""
    taken: set[str] = set()
    fields = tuple(c_identifier(m, taken) for m in trace.measurements)
    meas = [symbols((), trace.dtype, "m_" + f) for f in fields]
    ref = symbols((), trace.dtype, "ref")
    init = Program()
    init_state = run_closed(init, trace.init, [*meas, ref])
    state = [symbols(leaf.shape, leaf.dtype, "s_" + leaf.c_name) for leaf in trace.state]
    step = Program()
    command, *step_state = run_closed(step, trace.step, [*meas, ref, *state])
    return Lowered(trace, fields, init, tuple(init_state), step, command[()], tuple(step_state))
