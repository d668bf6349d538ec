"""C99 export of a controller: one dependency-free ``<name>.h`` / ``<name>.c`` pair.

The controller's ``init_state`` and ``__call__`` are traced to jaxprs with the tuned
gains and the control period folded in as constants (:mod:`.trace`), interpreted into
straight-line scalar code (:mod:`.scalar`) and printed as C::

    typedef struct { float v_out; float i_L; float v_in; float y; } controller_meas;
    typedef struct { float K; float i_hat; } controller_state;
    void  controller_init(controller_state *state, const controller_meas *meas, float ref);
    float controller_step(controller_state *state, const controller_meas *meas, float ref);

``controller_init`` once before the first period, ``controller_step`` once per control
period; the command it returns is the one the JAX controller returns (before the
simulator's saturation to the input limits). Link with ``-lm``.
"""

import dataclasses
import re
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..controllers.base import AbstractController
from .scalar import Op, Sym, element_name, op_counts
from .trace import _RESERVED, lower, trace_controller

PRECISIONS = ("float", "double")

_INFIX = {
    "add": "+",
    "sub": "-",
    "mul": "*",
    "div": "/",
    "lt": "<",
    "le": "<=",
    "gt": ">",
    "ge": ">=",
    "eq": "==",
    "ne": "!=",
}
_FUNCTIONS = {  # op -> C99 <math.h> function (double name; float adds "f")
    "sqrt": "sqrt",
    "cbrt": "cbrt",
    "exp": "exp",
    "exp2": "exp2",
    "expm1": "expm1",
    "log": "log",
    "log1p": "log1p",
    "tanh": "tanh",
    "sin": "sin",
    "cos": "cos",
    "tan": "tan",
    "asin": "asin",
    "acos": "acos",
    "atan": "atan",
    "sinh": "sinh",
    "cosh": "cosh",
    "asinh": "asinh",
    "acosh": "acosh",
    "atanh": "atanh",
    "floor": "floor",
    "ceil": "ceil",
    "round_away": "round",
    "round_even": "nearbyint",
    "erf": "erf",
    "pow": "pow",
    "atan2": "atan2",
    "nextafter": "nextafter",
    "rem": "fmod",
    "max": "fmax",
    "min": "fmin",
    "abs": "fabs",
}


@dataclasses.dataclass(frozen=True)
class CCode:
    """A generated file pair and what it computes.

    ``fields``: ``(measurement name, C field)`` of the measurement struct; ``state``:
    the state leaves (``c_name``, ``shape``, C type) in struct order; ``step_ops``:
    operations per step by category (``ops_per_step`` their sum).
    """

    name: str
    header: str
    source: str
    precision: str
    class_name: str
    dt: float
    fields: tuple[tuple[str, str], ...]
    state: tuple[tuple[str, tuple[int, ...], str], ...]
    step_ops: dict[str, int]
    init_ops: int

    @property
    def ops_per_step(self) -> int:
        return sum(self.step_ops.values())

    @property
    def state_size(self) -> int:
        """Scalar values kept between control periods."""
        return sum(int(np.prod(shape, dtype=int)) for _, shape, _ in self.state)

    def write(self, directory: Path | str) -> tuple[Path, Path]:
        """Write ``<name>.h`` and ``<name>.c`` into ``directory`` (created)."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        h, c = out / f"{self.name}.h", out / f"{self.name}.c"
        h.write_text(self.header)
        c.write_text(self.source)
        return h, c

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["state"] = [[n, list(s), t] for n, s, t in self.state]
        d["fields"] = [list(f) for f in self.fields]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CCode":
        d = dict(d)
        d["fields"] = tuple((str(a), str(b)) for a, b in d["fields"])
        d["state"] = tuple((str(n), tuple(int(x) for x in s), str(t)) for n, s, t in d["state"])
        d["step_ops"] = {str(k): int(v) for k, v in d["step_ops"].items()}
        for key in ("name", "header", "source", "precision", "class_name"):
            if not isinstance(d[key], str):
                raise ValueError(f"C export: '{key}' must be text")
        return cls(**d)


def _comment(text: str) -> str:
    """Text that is safe inside a C block comment (printable ASCII, no ``*/``)."""
    text = "".join(ch if 32 <= ord(ch) < 127 else "?" for ch in str(text))
    return text.replace("*/", "* /").replace("/*", "/ *")


class _Printer:
    def __init__(self, precision: str):
        if precision not in PRECISIONS:
            raise ValueError(f"C export: precision must be one of {PRECISIONS}, got {precision!r}")
        self.real = precision
        self.suffix = "f" if precision == "float" else ""
        self.names: dict[str, str] = {}

    def ctype(self, dtype) -> str:
        dtype = np.dtype(dtype)
        if dtype.kind == "f":
            return self.real
        if dtype.kind == "b":
            return "int"
        long = "long long" if dtype.itemsize > 4 else "int"
        return ("unsigned " if dtype.kind == "u" else "") + long

    def literal(self, item) -> str:
        a = np.asarray(item)
        if a.dtype.kind == "b":
            return "1" if bool(a) else "0"
        if a.dtype.kind in "iu":
            return f"{int(a)}" + ("LL" if abs(int(a)) > 2**31 - 1 else "")
        x = float(a)
        if np.isnan(x):
            return "NAN"
        if np.isinf(x):
            return "INFINITY" if x > 0 else "(-INFINITY)"
        # the shortest text that reads back as the same value in the C type
        s = str(np.float32(x)) if self.real == "float" else repr(x)
        if not any(ch in s for ch in ".e"):
            s += ".0"
        s += self.suffix
        return f"({s})" if s.startswith("-") else s

    def item(self, item) -> str:
        if isinstance(item, Sym):
            return self.names.get(item.name, item.name)
        return self.literal(item)

    def fn(self, name: str) -> str:
        return name + self.suffix

    def expr(self, op: Op) -> str:
        a = [self.item(x) for x in op.args]
        kind = op.out.dtype.kind
        first = op.args[0]
        arg_kind = (first.dtype if isinstance(first, Sym) else np.asarray(first).dtype).kind
        one = self.literal(np.ones((), op.out.dtype)[()]) if kind == "f" else "1"
        name = op.op
        if name in _INFIX:
            return f"{a[0]} {_INFIX[name]} {a[1]}"
        if name in ("and", "or", "xor"):
            if kind == "b":
                return f"{a[0]} {({'and': '&&', 'or': '||', 'xor': '!='})[name]} {a[1]}"
            return f"{a[0]} {({'and': '&', 'or': '|', 'xor': '^'})[name]} {a[1]}"
        if name == "not":
            return f"!{a[0]}" if kind == "b" else f"~{a[0]}"
        if name == "neg":
            return f"-{a[0]}"
        if name == "select":
            pred, cases = a[0], a[1:]
            if len(cases) == 2:
                return f"{pred} ? {cases[1]} : {cases[0]}"
            return " : ".join(f"{pred} == {i} ? {c}" for i, c in enumerate(cases[:-1])) + (
                f" : {cases[-1]}"
            )
        if name == "convert":
            if kind == "b":
                return f"{a[0]} != 0"
            return f"({self.ctype(op.out.dtype)}){a[0]}"
        if name == "sign":
            if kind == "f":
                zero = self.literal(np.zeros((), op.out.dtype)[()])
                return f"{a[0]} > {zero} ? {one} : ({a[0]} < {zero} ? -{one} : {a[0]})"
            return f"({a[0]} > 0) - ({a[0]} < 0)"
        if name == "is_finite":
            return f"isfinite({a[0]}) != 0"
        if name == "rsqrt":
            return f"{one} / {self.fn('sqrt')}({a[0]})"
        if name == "logistic":
            return f"{one} / ({one} + {self.fn('exp')}(-{a[0]}))"
        if kind != "f" and arg_kind != "f":  # integer forms of the float functions
            if name in ("max", "min"):
                return f"{a[0]} {'>' if name == 'max' else '<'} {a[1]} ? {a[0]} : {a[1]}"
            if name == "abs":
                return f"{a[0]} < 0 ? -{a[0]} : {a[0]}"
            if name == "rem":
                return f"{a[0]} % {a[1]}"
            raise ValueError(f"C export: no integer form of '{name}'")
        return f"{self.fn(_FUNCTIONS[name])}({', '.join(a)})"


def _element(name: str, idx: tuple[int, ...]) -> str:
    return name + "".join(f"[{i}]" for i in idx)


def _body(printer: _Printer, ops: list[Op], sources: dict[str, tuple[str, str]], writes, ret):
    """Statements of one C function: copies of the inputs it uses, the operations, the
    state writes ``(lvalue, item)`` and ``return ret`` (None: no return)."""
    printer.names = {op.out.name: f"t{i}" for i, op in enumerate(ops)}
    items = [x for op in ops for x in op.args] + [x for _, x in writes] + [ret]
    used = {x.name for x in items if isinstance(x, Sym)}
    copies = [
        f"    const {ctype} {sym} = {source};"
        for sym, (source, ctype) in sources.items()
        if sym in used and source != sym
    ]
    read = {source.split("->")[0] for sym, (source, _) in sources.items() if sym in used}
    if writes:
        read.add("state")
    lines = [f"    (void){param};" for param in ("state", "meas", "ref") if param not in read]
    lines += copies
    for op in ops:
        ctype, out = printer.ctype(op.out.dtype), printer.names[op.out.name]
        lines.append(f"    const {ctype} {out} = {printer.expr(op)};")
    lines += [f"    {lvalue} = {printer.item(item)};" for lvalue, item in writes]
    if ret is not None:
        lines.append(f"    return {printer.item(ret)};")
    return lines


def _describe_counts(counts: dict[str, int]) -> str:
    parts = [f"{n} {cat}" for cat, n in counts.items() if n]
    return ", ".join(parts) if parts else "none"


def _module_doc(controller) -> str:
    module = sys.modules.get(type(controller).__module__)
    doc = (getattr(module, "__doc__", None) or "").strip()
    return doc.splitlines()[0] if doc else ""


def _gain_lines(controller: AbstractController) -> tuple[list[str], list[str]]:
    """``name = value unit`` of every gain, ``name = value`` of every static number."""
    lines = []
    try:
        bounds = controller.bounds()
    except Exception:  # the comment is informative only
        bounds = {}
    for name, value in controller.gains().items():
        arr = np.asarray(value)
        text = " ".join(str(x) for x in arr.reshape(-1))
        unit = getattr(bounds.get(name), "unit", "")
        lines.append(f"{name} = {text}" + (f" {unit}" if unit else ""))
    fixed = []
    for f in dataclasses.fields(controller):
        if not f.metadata.get("static"):
            continue
        v = getattr(controller, f.name)
        v = getattr(v, "value", v)
        if isinstance(v, bool):
            continue
        if isinstance(v, int | float):
            fixed.append(f"{f.name} = {v:.9g}")
        elif isinstance(v, str):
            fixed.append(f"{f.name} = {v}")
    return lines, fixed


def generate_c(
    controller: AbstractController,
    nominal: dict,
    *,
    name: str = "controller",
    precision: str = "float",
    measurements: Sequence[str] | None = None,
    description: str | None = None,
) -> CCode:
    """C99 source of ``controller`` at the control period ``nominal["control_period"]``.

    **Arguments:**

    - ``controller``: the tuned module (its gains become constants).
    - ``nominal``: the nominal values the controller was built from (``control_period``).
    - ``name``: prefix of the files, types and functions (a C identifier).
    - ``precision``: ``"float"`` (default) or ``"double"``.
    - ``measurements``: the plant's measurement names, the fields of the measurement
      struct (default: the names the controller reads).
    - ``description``: one line on the control law for the header comment (default: the
      first line of the controller module's docstring).

    Raises :class:`~gencontrol_jax.codegen.UnsupportedPrimitive` naming a primitive the
    export does not cover.

    Example::

        ctrl = gc.get_template("adaptive_smc").default(nominal)
        code = generate_c(ctrl, nominal, measurements=("y", "v_out", "i_L", "v_in"))
        code.write("out/")  # out/controller.h, out/controller.c
    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,47}", name) or name in _RESERVED:
        raise ValueError(f"C export: name must be a C identifier, got {name!r}")
    printer = _Printer(precision)
    lowered = lower(trace_controller(controller, nominal, measurements=measurements))
    trace = lowered.trace
    real = printer.real
    meas_t, state_t = f"{name}_meas", f"{name}_state"
    sources = {f"m_{f}": (f"meas->{f}", real) for f in lowered.fields}
    sources["ref"] = ("ref", real)
    for leaf in trace.state:
        for idx in np.ndindex(leaf.shape):
            sym = element_name("s_" + leaf.c_name, idx)
            sources[sym] = (f"state->{_element(leaf.c_name, idx)}", printer.ctype(leaf.dtype))

    def writes(values: Sequence[np.ndarray]):
        out = []
        for leaf, value in zip(trace.state, values):
            for idx in np.ndindex(leaf.shape):
                out.append((f"state->{_element(leaf.c_name, idx)}", value[idx]))
        return out

    init_ops, step_ops = lowered.init_ops(), lowered.step_ops()
    init_body = _body(printer, init_ops, sources, writes(lowered.init_state), None)
    step_body = _body(printer, step_ops, sources, writes(lowered.step_state), lowered.command)
    counts = op_counts(step_ops)
    state_fields = tuple(
        (leaf.c_name, leaf.shape, printer.ctype(leaf.dtype)) for leaf in trace.state if leaf.size
    )
    header = _header(
        name, printer, controller, trace, lowered, counts, len(init_ops), state_fields, description
    )
    init_sig = f"void {name}_init({state_t} *state, const {meas_t} *meas, {real} ref)"
    step_sig = f"{real} {name}_step({state_t} *state, const {meas_t} *meas, {real} ref)"
    source = "\n".join(
        [
            f"/* {name}.c: generated by gencontrol_jax from the traced controller",
            f" * {_comment(trace.class_name)}; see {name}.h. Straight-line C99 in {real};",
            " * link with -lm. */",
            "",
            f'#include "{name}.h"',
            "",
            "#include <math.h>",
            "",
            init_sig,
            "{",
            *init_body,
            "}",
            "",
            step_sig,
            "{",
            *step_body,
            "}",
            "",
        ]
    )
    return CCode(
        name=name,
        header=header,
        source=source,
        precision=precision,
        class_name=trace.class_name,
        dt=trace.dt,
        fields=tuple(zip(trace.measurements, lowered.fields)),
        state=state_fields,
        step_ops=counts,
        init_ops=len(init_ops),
    )


def _header(name, printer, controller, trace, lowered, counts, n_init, state_fields, description):
    real = printer.real
    guard = f"{name.upper()}_H"
    gains, fixed = _gain_lines(controller)
    doc = description if description is not None else _module_doc(controller)
    structure = getattr(getattr(controller, "structure", None), "value", "")
    family = getattr(controller, "family", None)
    families = family if isinstance(family, tuple) else (family,)
    family_text = ", ".join(getattr(f, "__name__", str(f)) for f in families if f is not None)
    n_state = sum(int(np.prod(s, dtype=int)) for _, s, _ in state_fields)
    state_bytes = sum(
        int(np.prod(s, dtype=int)) * (8 if t in ("double", "long long") else 4)
        for _, s, t in state_fields
    )
    total = sum(counts.values())
    for_plants = f"for {family_text} plants" if family_text else ""
    kind = "; ".join(t for t in (structure, for_plants) if t)
    paragraphs = [
        f"{name}.h: C99 export of the controller {trace.class_name}"
        + (f" ({kind})" if kind else "")
        + ". Generated by gencontrol_jax from the traced init_state and __call__ (jaxprs), "
        "with the tuned gains and the control period folded in as constants. Do not edit.",
        "",
        f"Source structure: {trace.class_name}" + (f": {doc}" if doc else ""),
        "Gains:",
        *[f"  {g}" for g in gains],
    ]
    if fixed:
        paragraphs += ["Fixed parameters: " + ", ".join(fixed)]
    paragraphs += [
        f"Control period: {trace.dt:.9g} s ({1.0 / trace.dt:.6g} Hz); call {name}_step once "
        "per period with that period's measurements and reference.",
        f"Cost per step: {total} operations ({_describe_counts(counts)}); {name}_init: "
        f"{n_init} operations. State: {n_state} values ({state_bytes} bytes).",
        f"Arithmetic: {real} (the JAX controller ran in {trace.dtype}).",
        "",
        "Usage:",
        f"  {name}_state st;",
        f"  {name}_meas m;                   fill every field from the sensors",
        f"  {name}_init(&st, &m, ref);       once, with the first sample",
        f"  u = {name}_step(&st, &m, ref);   every control period",
        "The command u is the controller's own; saturate it to the actuator's limits.",
    ]
    lines = ["/*"]
    for text in paragraphs:
        text = _comment(text)
        indent = " " * (len(text) - len(text.lstrip()))
        wrapped = textwrap.wrap(text, 88, subsequent_indent=indent + "  ") if text else [""]
        lines += [(" * " + w).rstrip() for w in wrapped]
    lines.append(" */")
    meas_fields = [
        f"    {real} {field};" + (f"  /* {_comment(m)} */" if m != field else "")
        for m, field in zip(trace.measurements, lowered.fields)
    ]
    state_lines = [
        f"    {ctype} {c_name}{''.join(f'[{d}]' for d in shape)};"
        + (f"  /* {_comment(path)} */" if path != c_name else "")
        for (c_name, shape, ctype), path in zip(
            state_fields, [leaf.path for leaf in trace.state if leaf.size]
        )
    ] or ["    unsigned char unused; /* the controller keeps no state */"]
    return "\n".join(
        [
            *lines,
            f"#ifndef {guard}",
            f"#define {guard}",
            "",
            "#ifdef __cplusplus",
            'extern "C" {',
            "#endif",
            "",
            "/* The plant's measurements at the sampling instant (SI units). */",
            "typedef struct {",
            *meas_fields,
            f"}} {name}_meas;",
            "",
            "/* The controller's internal state, carried from one period to the next. */",
            "typedef struct {",
            *state_lines,
            f"}} {name}_state;",
            "",
            f"/* Set the state from the first sample (before the first {name}_step). */",
            f"void {name}_init({name}_state *state, const {name}_meas *meas, {real} ref);",
            "",
            "/* One control period: update the state, return the command. */",
            f"{real} {name}_step({name}_state *state, const {name}_meas *meas, {real} ref);",
            "",
            "#ifdef __cplusplus",
            "}",
            "#endif",
            "",
            f"#endif /* {guard} */",
            "",
        ]
    )


def export_c(
    controller: AbstractController,
    nominal: dict,
    path: Path | str,
    **options,
) -> CCode:
    """Write ``<name>.h`` and ``<name>.c`` of ``controller`` into the folder ``path``.

    Options as :func:`generate_c` (``name``, ``precision``, ``measurements``,
    ``description``). Traces the controller in this process: for a run folder's
    (untrusted) candidate use ``gencontrol export RUN --c DIR``, which traces it in a
    worker.

    Example::

        code = gc.export_c(ctrl, nominal, "out/", precision="double")
        code.ops_per_step, code.state_size
    """
    code = generate_c(controller, nominal, **options)
    code.write(path)
    return code
