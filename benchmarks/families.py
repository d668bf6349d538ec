"""Any converter, offline: the rule policy against a textbook hand-tuned cascaded PI.

For every registered converter (boost, CPL boost, buck, inverting buck-boost) with a
load step and an input-voltage step, this runs the case of
``tests/test_families.py``: the hand-tuned average-current-mode cascade (inner loop at
f_sw / 10, outer 5x slower) sets the spec from its own switched-model figures (1.5x,
with floors), then the offline design starts from the family's first rung with the
test's budget. Prints the hand-tuned figures, the design's lineage and its figures on
the switched model, and writes ``benchmarks/results/families.md`` / ``.json``.

    python benchmarks/families.py
"""

import importlib.util
import json
import shutil
import time
from pathlib import Path

import gencontrol_jax as gc
from gencontrol_jax.search import design

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"


def _cases():
    spec = importlib.util.spec_from_file_location("families", ROOT / "tests" / "test_families.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    mod = _cases()
    rows = []
    for kind in sorted(mod.CASES):
        cfg, limits, hand = mod.case(kind)
        objective = gc.Objective(spec=gc.Spec(**limits), weights=cfg.objective.weights)
        out = Path("runs/families") / kind
        if out.exists():
            shutil.rmtree(out)
        t0 = time.perf_counter()
        res = design(
            cfg.plant, cfg.scenario, run_dir=out, objective=objective, settings=mod.SETTINGS
        )
        wall = time.perf_counter() - t0
        sw = gc.simulate(cfg.plant.switched(), res.controller, cfg.scenario).metrics.summary()
        row = {
            "kind": kind,
            "plant": type(cfg.plant).__name__,
            "limits": limits,
            "hand": {k: float(hand[k]) for k in mod.SPEC_KEYS},
            "design": {k: float(sw[k]) for k in mod.SPEC_KEYS},
            "lineage": [(a.class_name, a.cost) for a in res.lineage],
            "verdict": res.best.diagnosis.verdict.text(),
            "seconds": wall,
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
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


if __name__ == "__main__":
    gc.use_host_devices()  # every core a JAX device (GENCONTROL_HOST_DEVICES=n to choose)
    main()
