"""Any converter, offline: the rule policy against a textbook hand-tuned cascaded PI.

For every registered converter (boost, CPL boost, buck, inverting buck-boost) with a
load step and an input-voltage step, this runs the case of
``tests/test_families.py``: the hand-tuned average-current-mode cascade (inner loop at
f_sw / 10, outer 5x slower) sets the spec from its own switched-model figures (1.5x,
with floors), then the offline design starts from the family's first rung with the
test's budget. Prints the hand-tuned figures, the design's lineage and its figures on
the switched model, and writes ``benchmarks/results/families.md`` / ``.json``.

    python benchmarks/families.py [--kinds buck boost ...]
    python benchmarks/families.py --workers ray [--ray-workers 1 2]

``--workers ray`` then designs every converter again, each design one Ray task, on 1
and 2 worker slots, and prints designs per minute beside the in-process rate and whether
every row equals its in-process row (``benchmarks/across_workers.py``; written to
``benchmarks/results/families_workers.json``). A design inside a Ray task runs its
candidates in its own local sandboxed workers, as ``design()`` does by default.
"""

import argparse
import functools
import importlib.util
import json
import shutil
import time
from pathlib import Path

import across_workers

import gencontrol_jax as gc
from gencontrol_jax.search import design
from gencontrol_jax.search.cluster import Workers

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"


def _cases():
    spec = importlib.util.spec_from_file_location("families", ROOT / "tests" / "test_families.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def design_kind(kind: str, root: Path) -> dict:
    """One converter's row: the hand-tuned spec, the design in ``root / kind``, its
    figures on the switched model (a Ray task's unit with ``--workers ray``)."""
    mod = _cases()
    cfg, limits, hand = mod.case(kind)
    objective = gc.Objective(spec=gc.Spec(**limits), weights=cfg.objective.weights)
    out = root / kind
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    res = design(cfg.plant, cfg.scenario, run_dir=out, objective=objective, settings=mod.SETTINGS)
    wall = time.perf_counter() - t0
    sw = gc.simulate(cfg.plant.switched(), res.controller, cfg.scenario).metrics.summary()
    return {
        "kind": kind,
        "plant": type(cfg.plant).__name__,
        "limits": limits,
        "hand": {k: float(hand[k]) for k in mod.SPEC_KEYS},
        "design": {k: float(sw[k]) for k in mod.SPEC_KEYS},
        "lineage": [(a.class_name, a.cost) for a in res.lineage],
        "verdict": res.best.diagnosis.verdict.text(),
        "seconds": wall,
    }


def main(argv=None) -> dict:
    mod = _cases()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", nargs="+", choices=sorted(mod.CASES), default=sorted(mod.CASES))
    across_workers.add_arguments(ap)
    args = ap.parse_args(argv)
    rows = []
    t_all = time.perf_counter()
    for kind in args.kinds:
        row = design_kind(kind, Path("runs/families"))
        rows.append(row)
        print(json.dumps(row), flush=True)
    wall = time.perf_counter() - t_all
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "families.json").write_text(json.dumps(rows, indent=2))

    def pct(d):
        return ", ".join(f"{d[k]:.2%}" for k in mod.SPEC_KEYS)

    lines = [
        "| converter | spec (overshoot, peak deviation, steady-state error) | hand-tuned "
        "cascade (switched) | lineage (J) | design (switched) | time |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lineage = " -> ".join(f"{c} ({j:.3g})" for c, j in r["lineage"])
        lines.append(
            f"| {r['kind']} | < {pct(r['limits'])} | {pct(r['hand'])} | {lineage} | "
            f"{pct(r['design'])} | {r['seconds']:.0f} s |"
        )
    (RESULTS / "families.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if args.workers == Workers.RAY:
        root = Path("runs/families/ray").resolve()  # absolute: a Ray worker's folder may differ
        report = across_workers.measure(
            functools.partial(design_kind, root=root),
            args.kinds,
            rows,
            wall,
            slots=args.ray_workers,
            timing=("seconds",),
        )
        (RESULTS / "families_workers.json").write_text(json.dumps(report, indent=2))
    return {"rows": rows}


if __name__ == "__main__":
    gc.use_host_devices()  # every core a JAX device (GENCONTROL_HOST_DEVICES=n to choose)
    main()
