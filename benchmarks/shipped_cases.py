"""Design every shipped example config offline and print each verdict and J by term.

For each config in ``gencontrol_jax/configs/`` this runs the same design run as
``gencontrol design CONFIG --no-report`` (rule policy, the config's own budgets and
seed), then prints the lineage, the verdict (every check the run made: nominal, batch,
switched model, reference solver, solver agreement) and the final design's J split
into its terms. Writes ``benchmarks/results/shipped_cases.json`` and a Markdown
summary ``benchmarks/results/shipped_cases.md`` (the README's table comes from it).

    python benchmarks/shipped_cases.py [--configs paper_case dc_motor ...] [--out runs/shipped]
"""

import argparse
import json
import shutil
import time
from pathlib import Path

import gencontrol_jax as gc
from gencontrol_jax.config import PAPER_CASE, load_config
from gencontrol_jax.search import DesignSettings, design

RESULTS = Path(__file__).parent / "results"
CONFIGS = sorted(p.stem for p in PAPER_CASE.parent.glob("*.toml"))


def run_one(name: str, out: Path) -> dict:
    cfg = load_config(PAPER_CASE.parent / f"{name}.toml")
    settings = DesignSettings(**{**cfg.design, "baselines": ()})
    run_dir = out / name
    if run_dir.exists():
        shutil.rmtree(run_dir)
    t0 = time.perf_counter()
    res = design(
        cfg.plant,
        cfg.scenario,
        run_dir=run_dir,
        batch=cfg.batch,
        objective=cfg.objective,
        settings=settings,
        extra_config={"config": cfg.raw},
        implementation=cfg.implementation,
    )
    wall = time.perf_counter() - t0
    best = res.best
    return {
        "config": name,
        "wall_s": wall,
        "lineage": [(a.class_name, a.cost) for a in res.lineage],
        "best": best.class_name if best else None,
        "J": best.cost if best else None,
        "verdict": best.diagnosis.verdict.to_dict() if best else None,
        "terms": list(best.diagnosis.terms) if best else [],
        "stop": res.stop_reason,
    }


def markdown(rows: list[dict]) -> str:
    out = []
    for r in rows:
        lineage = " -> ".join(f"{c} ({j:.3g})" for c, j in r["lineage"])
        out += [
            f"**{r['config']}**: {lineage}; {r['verdict']['text'] if r['verdict'] else '-'} "
            f"({r['wall_s']:.0f} s)",
            "",
            "| term | contribution | share of J |",
            "|---|---|---|",
        ]
        for t in sorted(r["terms"], key=lambda t: -abs(t["contribution"])):
            if abs(t["contribution"]) >= 1e-4 * max(abs(r["J"] or 0), 1e-12):
                out.append(f"| {t['term']} | {t['contribution']:.4g} | {100 * t['share']:.0f} % |")
        out.append("")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=CONFIGS, choices=CONFIGS)
    ap.add_argument("--out", default="runs/shipped")
    args = ap.parse_args()
    rows = []
    for name in args.configs:
        row = run_one(name, Path(args.out))
        rows.append(row)
        print(f"{name}: {row['best']} J {row['J']:.4g}; {row['verdict']['text']}", flush=True)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "shipped_cases.json").write_text(json.dumps(rows, indent=2))
    (RESULTS / "shipped_cases.md").write_text(markdown(rows))
    print(markdown(rows))


if __name__ == "__main__":
    gc.use_host_devices()  # every core a JAX device (GENCONTROL_HOST_DEVICES=n to choose)
    main()
