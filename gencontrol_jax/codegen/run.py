"""C export of a run folder's best design.

The design's source may have been written by a language model, and tracing it runs it,
so the tracing happens in a worker process (as for the report): the worker returns the
C text, and this process accepts it only if every line has a shape the generator
writes (:mod:`.validate`: arithmetic over the function's locals, the declared struct
fields and ``<math.h>`` functions, nothing else), then writes the two files under the
names it chose itself.
"""

import re
from pathlib import Path

from ..search.history import rank
from ..search.store import RunStore
from ..search.worker import WorkerPool
from .c import PRECISIONS, CCode
from .validate import UnsafeC, validate_c


def export_run_c(
    run_dir: Path | str,
    directory: Path | str,
    *,
    name: str = "controller",
    precision: str = "float",
) -> CCode:
    """Write ``<name>.h`` / ``<name>.c`` of the best design in ``run_dir`` into
    ``directory``; the measurement struct has the run's plant's measurement names.

    Example::

        code = export_run_c("runs/paper", "out/")
        print(code.ops_per_step, code.state_size)
    """
    if precision not in PRECISIONS:
        raise ValueError(f"C export: precision must be one of {PRECISIONS}, got {precision!r}")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]{0,47}", name):
        raise ValueError(f"C export: name must be a C identifier (at most 48 chars), got {name!r}")
    store = RunStore(run_dir)
    if not (Path(run_dir) / "config.json").exists():
        raise FileNotFoundError(f"{run_dir}: not a run folder (no config.json)")
    tuned = [a for a in store.attempts() if a.ok]
    if not tuned:
        raise ValueError(f"{run_dir}: no tuned design to export yet")
    best = min(tuned, key=rank)
    spec = best.controller_spec()
    pool = WorkerPool(
        {"problems": store.problem(), "nominal": store.config["nominal"]}, spares=False
    )
    try:
        data = pool.run(
            {"task": "export_c", "controller": spec, "name": name, "precision": precision}
        )
    finally:
        pool.close()
    if not data.get("ok"):
        raise ValueError(f"{run_dir}: C export of {best.class_name} failed: {data.get('reason')}")
    try:
        code = CCode.from_dict(data["code"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{run_dir}: the worker's C export is malformed ({e})") from None
    if code.name != name or code.precision != precision:
        raise ValueError(f"{run_dir}: the worker returned C code for another name or precision")
    if not code.class_name.isidentifier():
        raise ValueError(f"{run_dir}: the worker's C export names no valid class")
    try:
        validate_c(code.header, code.source, name, precision)
    except UnsafeC as e:
        raise ValueError(f"{run_dir}: the worker's C export was refused: {e}") from None
    code.write(directory)
    return code
