"""The design process's check of C code a worker generated (an allow-list grammar).

A run's best design may be a language model's code, so it is traced (and its C text
printed) in a worker process. A worker that untrusted code took over could send back
any text; this module accepts only what the generator writes: the fixed preprocessor
lines and declarations of the file pair, the two functions' signatures, and statements
``const T tN = EXPR;`` / ``state->field[i] = EXPR;`` / ``return EXPR;`` whose
expressions use only numbers, the function's own locals, ``ref``, the declared fields
of the measurement and state structs (indices within their sizes), arithmetic,
comparison and logical operators, casts to the generator's types and the ``<math.h>``
functions it uses. Comments may say anything (they are closed before code resumes):
no call, pointer, address, string, array write out of bounds or preprocessor line of
the worker's choosing reaches the file.
"""

import re

from .c import _FUNCTIONS

_TYPES = (
    "float",
    "double",
    "int",
    "unsigned int",
    "long long",
    "unsigned long long",
    "unsigned char",
)
_TYPE = "|".join(re.escape(t) for t in _TYPES)
_IDENT = r"[A-Za-z_][A-Za-z0-9_]*"
_NUMBER = r"(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?(?:[fF]|LL|ULL|U)?"
_CALLS = {f for base in _FUNCTIONS.values() for f in (base, base + "f")} | {"isfinite"}
_CONSTANTS = {"NAN", "INFINITY"}
_TOKEN = re.compile(
    rf"\s*(?:(?P<num>{_NUMBER})|(?P<id>{_IDENT})|(?P<op>&&|\|\||<=|>=|==|!=|->|[-+*/%<>!?:(),~^|\[\]]))"
)


class UnsafeC(ValueError):
    """The worker's C text is not what the generator writes."""


def _strip_comments(text: str) -> str:
    out, i = [], 0
    while True:
        j = text.find("/*", i)
        k = text.find("*/", i)
        if k != -1 and (j == -1 or k < j):
            raise UnsafeC("a comment closes that was never opened")
        if j == -1:
            out.append(text[i:])
            break
        out.append(text[i:j])
        end = text.find("*/", j + 2)
        if end == -1:
            raise UnsafeC("a comment is never closed")
        out.append(" ")
        i = end + 2
    code = "".join(out)
    if "//" in code:
        raise UnsafeC("line comments are not written by the generator")
    return code


def _expression(expr: str, scope: set[str], fields: dict[str, dict[str, int]]) -> None:
    """Raise unless ``expr`` is arithmetic over known names (see the module doc)."""
    tokens = []
    pos = 0
    while pos < len(expr):
        if expr[pos:].strip() == "":
            break
        m = _TOKEN.match(expr, pos)
        if not m:
            raise UnsafeC(f"unexpected text in an expression: {expr[pos : pos + 20]!r}")
        tokens.append((m.lastgroup, m.group(m.lastgroup)))
        pos = m.end()
    i = 0
    while i < len(tokens):
        kind, tok = tokens[i]
        nxt = tokens[i + 1][1] if i + 1 < len(tokens) else ""
        if kind == "id":
            if tok in ("meas", "state"):
                if nxt != "->" or i + 2 >= len(tokens) or tokens[i + 2][0] != "id":
                    raise UnsafeC(f"'{tok}' is used other than as {tok}->field")
                field = tokens[i + 2][1]
                size = fields[tok].get(field)
                if size is None:
                    raise UnsafeC(f"{tok}->{field} is not a field of the struct")
                i += 3
                if i < len(tokens) and tokens[i][1] == "[":
                    if not (i + 2 < len(tokens) and tokens[i + 1][0] == "num"
                            and tokens[i + 2][1] == "]"):  # fmt: skip
                        raise UnsafeC(f"{tok}->{field}[...] needs a constant index")
                    if not (size > 1 and int(tokens[i + 1][1]) < size):
                        raise UnsafeC(f"{tok}->{field}[{tokens[i + 1][1]}] is out of bounds")
                    i += 3
                continue
            if tok in _CALLS:
                if nxt != "(":
                    raise UnsafeC(f"'{tok}' is used other than as a call")
            elif tok in ("unsigned", "long", "int", "float", "double", "char"):
                pass  # inside a cast; the cast's shape is checked below
            elif tok not in scope and tok not in _CONSTANTS:
                raise UnsafeC(f"'{tok}' is not a local, a parameter or a known function")
        elif tok in ("->", "[", "]"):
            raise UnsafeC(f"'{tok}' outside a struct field access")
        i += 1
    # casts: a parenthesised type name, and nothing else made of type words
    words = re.sub(rf"\(\s*(?:{_TYPE})\s*\)", " ", expr)
    if re.search(r"\b(?:unsigned|long|int|float|double|char)\b", words):
        raise UnsafeC("a type name outside a cast")


def validate_c(header: str, source: str, name: str, precision: str) -> None:
    """Raise :class:`UnsafeC` unless the pair is what :func:`generate_c` writes for
    ``name`` in ``precision`` (the shapes of lines; see the module doc)."""
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,47}", name):
        raise UnsafeC(f"bad name {name!r}")
    real = {"float": "float", "double": "double"}.get(precision)
    if real is None:
        raise UnsafeC(f"bad precision {precision!r}")
    guard = re.escape(name.upper()) + "_H"
    n = re.escape(name)
    fixed = {
        "#include <math.h>",
        f'#include "{name}.h"',
        f"#ifndef {name.upper()}_H",
        f"#define {name.upper()}_H",
        "#ifdef __cplusplus",
        'extern "C" {',
        "typedef struct {",
        "{",
        "}",
    }
    signature = re.compile(
        rf"(?:void {n}_init|{real} {n}_step)\({n}_state \*state, const {n}_meas \*meas, "
        rf"{real} ref\);?"
    )
    fields: dict[str, dict[str, int]] = {"meas": {}, "state": {}}
    pending: dict[str, int] = {}
    scope: set[str] = set()
    for where, text in (("header", header), ("source", source)):
        for raw in _strip_comments(text).splitlines():
            line = raw.strip()
            if not line or line in fixed:
                continue
            if re.fullmatch(r"#endif", line) or re.fullmatch(rf"#endif\s*{guard}", line):
                continue
            m = re.fullmatch(rf"(?:{_TYPE}) ({_IDENT})(?:\[(\d+)\])?;", line)
            if m and where == "header":
                pending[m.group(1)] = int(m.group(2) or 1)
                continue
            m = re.fullmatch(rf"\}} {n}_(meas|state);", line)
            if m and where == "header":
                fields[m.group(1)] = pending
                pending = {}
                continue
            if signature.fullmatch(line):
                scope = {"ref"}
                continue
            if where == "header":
                raise UnsafeC(f"header line not written by the generator: {line[:80]!r}")
            if re.fullmatch(r"\(void\)(?:ref|meas|state);", line):
                continue
            m = re.fullmatch(rf"const (?:{_TYPE}) ({_IDENT}) = (.+);", line)
            if m:
                if m.group(1) in scope or m.group(1) in _CALLS | {"meas", "state"}:
                    raise UnsafeC(f"'{m.group(1)}' declared twice")
                _expression(m.group(2), scope, fields)
                scope.add(m.group(1))
                continue
            m = re.fullmatch(rf"(state->{_IDENT}(?:\[\d+\])?) = (.+);", line)
            if m:
                _expression(m.group(1), scope, fields)
                _expression(m.group(2), scope, fields)
                continue
            m = re.fullmatch(r"return (.+);", line)
            if m:
                _expression(m.group(1), scope, fields)
                continue
            raise UnsafeC(f"source line not written by the generator: {line[:80]!r}")
    if not fields["meas"] and not fields["state"]:
        raise UnsafeC("no measurement or state struct declared")
