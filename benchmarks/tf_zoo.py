"""The design loop on generated transfer-function plants with random frequency/time specs.

Draws ``--per-category`` plants in each of three categories (first-, second- and
higher-order, orders 3-6), cycling stable / unstable / with input delay, each with a
random spec (phase margin >= U(30, 60) deg, 2 % settling time <= a random multiple of
the plant's open-loop settling time, overshoot < 25 %, steady-state error < 2 %; see
:func:`gencontrol_jax.tracking.generate_cases`). For each plant it runs the offline
design loop (rule policy, from a PI, PSO 32 x 20 per structure) on a unit reference
step and records whether the designed loop meets every limit, the structure found,
the simulations used and the wall time. Prints the success rate per category and
writes ``benchmarks/results/tf_zoo.json``.

    python benchmarks/tf_zoo.py [--per-category 10] [--seed 0] [--population 32]
"""

import argparse
import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import jax

import gencontrol_jax as gc  # noqa: F401  (host devices first)
from gencontrol_jax.search.loop import DesignSettings, design
from gencontrol_jax.tracking import CATEGORIES, generate_cases, tracking_case

RESULTS = Path(__file__).parent / "results"


def run_case(case, settings: DesignSettings, root: Path) -> dict:
    scenario, objective = tracking_case(case.plant, case.spec)
    t0 = time.perf_counter()
    res = design(case.plant, scenario, run_dir=root, objective=objective, settings=settings)
    wall = time.perf_counter() - t0
    best = res.best
    evals = sum(a.summary.get("evaluations", 0) for a in res.history.attempts if a.ok)
    specs = best.diagnosis.specs if best else {}
    return {
        "category": case.category,
        "kind": case.kind,
        "plant": case.plant.describe(),
        "spec": {r.key: r.limit.host_value for r in case.spec.limits()},
        "open_loop_settling_s": case.open_loop_settling,
        "passed": bool(best is not None and best.diagnosis.passed),
        "structure": best.class_name if best else None,
        "attempts": len(res.history.attempts),
        "lineage": [a.class_name for a in res.lineage],
        "values": {k: v["worst"] for k, v in specs.items()},
        "evaluations": int(evals),
        "periods": scenario.n_periods,
        "wall_s": wall,
        "stop": res.stop_reason,
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-category", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--population", type=int, default=32)
    ap.add_argument("--generations", type=int, default=20)
    ap.add_argument("--max-attempts", type=int, default=4)
    ap.add_argument("--out", type=Path, default=RESULTS / "tf_zoo.json")
    args = ap.parse_args(argv)
    settings = DesignSettings(
        start="pi",
        population=args.population,
        generations=args.generations,
        max_attempts=args.max_attempts,
        extra_rounds=0,
        verify=False,
        baselines=(),
    )
    cases = generate_cases(args.per_category, args.seed)
    rows = []
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for i, case in enumerate(cases):
            row = run_case(case, settings, Path(tmp) / f"case{i:02d}")
            # every plant compiles its own executables; drop them so a long run does not
            # exhaust the process's memory maps (LLVM "Cannot allocate memory" at ~27 cases)
            jax.clear_caches()
            rows.append(row)
            vals = row["values"]
            print(
                f"[{i + 1:2d}/{len(cases)}] {row['category']:12s} {row['kind']:8s} "
                f"{'PASS' if row['passed'] else 'FAIL'} {row['structure'] or '-':8s} "
                f"PM {vals.get('phase_margin', float('nan')):6.1f} "
                f"(>{row['spec']['phase_margin']:.0f}) Ts {vals.get('settling_time', 0):.3g}"
                f" (<{row['spec']['settling_time']:.3g}) s  OS {vals.get('overshoot', 0):.1%}"
                f"  {row['wall_s']:.0f} s",
                flush=True,
            )
    wall = time.perf_counter() - t_all
    by = defaultdict(list)
    for r in rows:
        by[r["category"]].append(r)
    summary = {}
    print(f"\n{'category':14s} {'passed':>8s} {'rate':>6s} {'simulations':>12s} {'wall s':>8s}")
    for cat in CATEGORIES:
        rs = by[cat]
        n_ok = sum(r["passed"] for r in rs)
        summary[cat] = {
            "n": len(rs),
            "passed": n_ok,
            "rate": n_ok / max(1, len(rs)),
            "evaluations": sum(r["evaluations"] for r in rs),
            "wall_s": sum(r["wall_s"] for r in rs),
        }
        s = summary[cat]
        print(
            f"{cat:14s} {n_ok:4d}/{len(rs):<3d} {s['rate']:6.0%} {s['evaluations']:12d} "
            f"{s['wall_s']:8.0f}"
        )
    total = sum(r["passed"] for r in rows)
    print(f"{'all':14s} {total:4d}/{len(rows):<3d} {total / len(rows):6.0%}   wall {wall:.0f} s")
    out = {
        "settings": {
            k: getattr(settings, k) for k in ("population", "generations", "max_attempts")
        },
        "seed": args.seed,
        "summary": summary,
        "overall_rate": total / len(rows),
        "wall_s": wall,
        "cases": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1, default=float))
    return out


if __name__ == "__main__":
    main()
