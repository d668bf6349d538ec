"""Tune every controller template on the paper's boost case, nominal and under uncertainty.

For each template in the library: PSO (then a short gradient polish) on the nominal
paper case, and separately on an uncertainty batch (L and C +-30 %, V_in 40-60 V:
all 8 corners plus nominal, J = mean over the batch). Each tuned controller is
then scored on both problems. Prints a table of metrics against the spec
(overshoot < 5 %, steady-state error < 2 %) with the tuning wall time, and writes
``benchmarks/results/paper_case.json``.

    python benchmarks/paper_case.py [--population 64] [--generations 30] [--templates ...]
"""

import argparse
import json
import time
import zlib
from pathlib import Path

import jax

import gencontrol_jax as gc
from gencontrol_jax.tuning import Problem, evaluate, tune

RESULTS = Path(__file__).parent / "results"
UNCERTAINTY = {"inductance": 0.3, "capacitance": 0.3, "input_voltage": 0.2}


def problems():
    plant, scenario, _ = gc.paper_case()
    nominal = Problem.build(plant, scenario)
    batch = Problem.build(*gc.uncertainty_batch(plant, scenario, UNCERTAINTY))
    return gc.nominal_values(plant, scenario), {"nominal": nominal, "batch": batch}


def run(templates, population, generations, polish_steps, seed, progress=print):
    nominal, probs = problems()
    rows = []
    for name in templates:
        template = gc.get_template(name).default(nominal)
        for tuned_on, problem in probs.items():
            # crc32, not hash(): str hashes are salted per process (PYTHONHASHSEED)
            key = jax.random.fold_in(
                jax.random.key(seed), zlib.crc32(f"{name}/{tuned_on}".encode())
            )
            res = tune(
                problem,
                template,
                key=key,
                population=population,
                generations=generations,
                polish_steps=polish_steps,
            )
            row = {
                "template": name,
                "tuned_on": tuned_on,
                "J": res.cost,
                "tune_s": res.wall_time,
                "evaluations": res.evaluations * problem.batch_size,
                "gains": res.gains,
                "polish_gain": res.polish.gain if res.polish else 0.0,
            }
            for label, p in probs.items():
                ev = evaluate(p, res.controller)
                s = ev.metrics.summary()
                row[label] = {
                    "J": ev.cost,
                    "passed": ev.passed,
                    "overshoot": s["overshoot"],
                    "undershoot": s["undershoot"],
                    "steady_state_error": s["steady_state_error"],
                    "settling_time": s["settling_time"],
                    "chattering_per_period": s["duty_variation"] / p.scenarios.n_periods,
                }
            rows.append(row)
            progress(
                f"{name:20s} tuned on {tuned_on:7s} J={res.cost:8.3f} ({res.wall_time:5.1f} s)"
            )
    return rows


def table(rows) -> str:
    head = (
        f"{'template':20s} {'tuned on':8s} {'J':>8s} | {'nominal':^34s} | {'batch (worst)':^34s}"
        f" | {'tune s':>6s} {'polish':>6s}"
    )
    sub = (
        f"{'':20s} {'':8s} {'':>8s} | {'OS %':>6s} {'US %':>6s} {'ess %':>6s} {'ts ms':>6s} "
        f"{'spec':>5s} | {'OS %':>6s} {'US %':>6s} {'ess %':>6s} {'ts ms':>6s} {'spec':>5s} |"
    )
    lines = [head, sub, "-" * len(head)]
    for r in rows:
        cells = []
        for label in ("nominal", "batch"):
            m = r[label]
            cells.append(
                f"{100 * m['overshoot']:6.2f} {100 * m['undershoot']:6.2f} "
                f"{100 * m['steady_state_error']:6.2f} {1e3 * m['settling_time']:6.1f} "
                f"{'pass' if m['passed'] else 'FAIL':>5s}"
            )
        lines.append(
            f"{r['template']:20s} {r['tuned_on']:8s} {r['J']:8.3f} | {cells[0]} | "
            f"{cells[1]} | {r['tune_s']:6.1f} {100 * r['polish_gain']:5.1f}%"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--templates", nargs="+", default=list(gc.TEMPLATES))
    ap.add_argument("--population", type=int, default=64)
    ap.add_argument("--generations", type=int, default=30)
    ap.add_argument("--polish-steps", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS / "paper_case.json")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = run(args.templates, args.population, args.generations, args.polish_steps, args.seed)
    print()
    print("Spec: overshoot < 5 %, steady-state error < 2 % (worst segment; batch: worst member).")
    print("OS/US: overshoot / undershoot incl. load-step peaks; ts: 2 % settling, worst segment.")
    print(table(rows))
    print(f"\ntotal wall time {time.perf_counter() - t0:.1f} s on {len(jax.devices())} device(s)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {"population": args.population, "generations": args.generations, "rows": rows},
            indent=2,
            default=float,
        )
    )
    print(f"wrote {args.out}")
    return rows


if __name__ == "__main__":
    gc.use_host_devices()  # every core a JAX device (GENCONTROL_HOST_DEVICES=n to choose)
    main()
