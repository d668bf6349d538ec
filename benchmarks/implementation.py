"""Designs made with and without implementation effects, each scored on both loops.

Loads the best controller of two design runs of the paper case, one made on the ideal
loop and one made as implemented (12-bit ADCs, 0.2 % RMS voltage-sensor noise, a
10-bit PWM; ``gencontrol_jax/configs/paper_case_implemented.toml``), and evaluates
each on the ideal loop and on the implemented loop (the implemented run's problems,
and the same problems with ``.ideal``), on the nominal case and on the uncertainty
batch, with the noise seed of the run and with fresh seeds (is the design tuned to
one noise draw?). Prints a table and writes ``benchmarks/results/implementation.json``.

    gencontrol design --out runs/ideal
    gencontrol design gencontrol_jax/configs/paper_case_implemented.toml --out runs/implemented
    python benchmarks/implementation.py --ideal runs/ideal --implemented runs/implemented
"""

import argparse
import json
import time
from pathlib import Path

import equinox as eqx
import jax

import gencontrol_jax as gc
from gencontrol_jax.search import RunStore, load_best
from gencontrol_jax.tuning import evaluate

RESULTS = Path(__file__).parent / "results"
COLUMNS = ("overshoot", "peak_deviation", "settling_time", "steady_state_error")


def _with_seed(problem, seed: int):
    impl = problem.implementation
    key = jax.random.key_data(jax.random.key(seed))
    return eqx.tree_at(lambda p: p.implementation.key, problem, key) if impl else problem


def run(ideal_dir: Path, implemented_dir: Path, seeds: tuple[int, ...]) -> list[dict]:
    problems = RunStore(implemented_dir).problem()
    if problems["nominal"].implementation is None:
        raise SystemExit(f"{implemented_dir}: that run has no implementation effects")
    designs = {"ideal": load_best(ideal_dir), "implemented": load_best(implemented_dir)}
    loops = {"ideal loop": lambda p: p.ideal}
    for s in seeds:
        loops[f"as implemented (seed {s})"] = lambda p, s=s: _with_seed(p, s)
    rows = []
    for design, ctrl in designs.items():
        for loop, make in loops.items():
            row = {"design": design, "class": type(ctrl).__name__, "loop": loop}
            t0 = time.perf_counter()
            for case in ("nominal", "batch"):
                if problems[case] is None:
                    continue
                ev = evaluate(make(problems[case]), ctrl)
                s = ev.summary()
                row[case] = {
                    "J": ev.cost,
                    "passed": bool(ev.passed),
                    **{k: float(s[k]) for k in COLUMNS},
                    "failures": [f["key"] for f in ev.failures],
                }
            row["seconds"] = time.perf_counter() - t0
            rows.append(row)
    return rows


def _table(rows: list[dict]) -> str:
    head = [
        "design",
        "loop",
        "J nominal",
        "J batch",
        "spec (batch)",
        "overshoot",
        "peak dev.",
        "settling",
        "ss error",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        b = r.get("batch") or r["nominal"]
        spec = "met" if b["passed"] else "not met: " + ", ".join(b["failures"])
        cells = [
            f"{r['design']} ({r['class']})",
            r["loop"],
            f"{r['nominal']['J']:.4g}",
            f"{r['batch']['J']:.4g}" if r.get("batch") else "-",
            spec,
            f"{100 * b['overshoot']:.2f} %",
            f"{100 * b['peak_deviation']:.2f} %",
            f"{1e3 * b['settling_time']:.1f} ms",
            f"{100 * b['steady_state_error']:.3f} %",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ideal", type=Path, default=Path("runs/ideal"))
    ap.add_argument("--implemented", type=Path, default=Path("runs/implemented"))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args(argv)
    gc.use_host_devices()
    rows = run(args.ideal, args.implemented, tuple(args.seeds))
    effects = RunStore(args.implemented).problem()["nominal"].implementation.describe()
    print(f"implementation effects: {effects}")
    print("worst case over the uncertainty batch (9 members); J: the design objective")
    print(_table(rows))
    RESULTS.mkdir(exist_ok=True)
    out = RESULTS / "implementation.json"
    out.write_text(json.dumps({"implementation": effects, "rows": rows}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
