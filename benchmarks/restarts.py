"""Independent swarms side by side (restarts): the J they reach, what they cost.

PSO on a structure's few gains is seed-sensitive: one seed's swarm settles on a worse
optimum than another's. ``tune(..., swarms=k)`` runs ``k`` independent swarms of one
structure in one program (every generation scores all their particles in one call,
``k`` times the lanes) and keeps the best. A different PSO scheme, so this script
reports it as such, on the design loop's own tune problem (the paper case and its
uncertainty batch, population 32, 20 generations) over several seeds, beside two
baselines run in the same invocation:

- **one swarm** (the design's default), the same key: swarm 0 of the ``k``-swarm run
  is this run, so the restarts' J is never worse (checked per row);
- **one swarm of ``k x`` the particles**, the same number of simulations as the
  restarts: whether the budget is better spent on independent swarms or one big one.

For each template: J per seed (median, worst, best) of each scheme and the steady-state
wall time of one tune (the best of ``--repeats`` calls after a first, compiling one;
the first call's excess over it is printed as the compile) with its ratio to one swarm.
On a CPU the simulation is mostly compute-bound at these lane counts, so ``k`` swarms
cost several times one (the ratio is printed); where lanes are cheap (a GPU, not
measured by this repo yet) they would cost less.

``--design`` also runs the paper design (offline rule policy, no report) with one
swarm and with ``k`` in this process, each twice (the first run fills the machine's
compilation cache, or loads what an earlier run left there; the second is warm), and
prints each lineage, the final J and both wall times.

    python benchmarks/restarts.py [--swarms 4] [--seeds 5] [--templates smc ...]
        [--design] [--out benchmarks/results/restarts.json]
"""

import argparse
import json
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import gencontrol_jax as gc

PAPER_BATCH = {"inductance": 0.3, "capacitance": 0.3, "input_voltage": 0.2}
TEMPLATES = ("smc", "smc_boundary_layer", "adaptive_smc")
RESULTS = Path(__file__).parent / "results"


def _timed(fn, repeats: int) -> tuple[object, float, float]:
    """``fn()``'s result, its steady-state time (best of ``repeats`` calls after the
    first) and the first call's excess over it (compile)."""
    t = time.perf_counter()
    out = fn()
    first = time.perf_counter() - t
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return out, best, max(first - best, 0.0)


def _stats(costs: list[float]) -> dict:
    return {
        "median": statistics.median(costs),
        "worst": max(costs),
        "best": min(costs),
        "costs": costs,
    }


def tune_rows(templates, seeds: int, swarms: int, population: int, generations: int, repeats):
    import jax

    case = gc.paper_case()
    problem = gc.Problem.build(
        *gc.uncertainty_batch(case.plant, case.scenario, PAPER_BATCH), case.objective
    )
    schemes = {
        "one swarm": dict(population=population, swarms=1),
        f"{swarms} swarms": dict(population=population, swarms=swarms),
        f"one swarm of {swarms * population}": dict(population=swarms * population, swarms=1),
    }
    rows = []
    for name in templates:
        ctrl = gc.get_template(name).default(case.nominal_values())
        row = {"template": name, "schemes": {}}
        for scheme, kw in schemes.items():
            costs = []
            timing = None
            for seed in range(seeds):

                def run(seed=seed, kw=kw, ctrl=ctrl):
                    return gc.tune(
                        problem, ctrl, key=jax.random.key(seed), generations=generations, **kw
                    )

                if timing is None:  # time the first seed's tune, reuse its result
                    res, steady, compile_s = _timed(run, repeats)
                    timing = {"tune_s": steady, "compile_s": compile_s}
                else:
                    res = run()
                costs.append(res.cost)
            row["schemes"][scheme] = {
                **_stats(costs),
                **timing,
                "simulations": kw["swarms"]
                * kw["population"]
                * (generations + 1)
                * problem.batch_size,
            }
        one = row["schemes"]["one swarm"]
        restarts = row["schemes"][f"{swarms} swarms"]
        # swarm 0 of the restarts is the one-swarm run: never worse, seed by seed
        row["never_worse"] = all(
            r <= o * (1 + 1e-6) for r, o in zip(restarts["costs"], one["costs"], strict=True)
        )
        for s in row["schemes"].values():
            s["time_ratio"] = s["tune_s"] / one["tune_s"]
        rows.append(row)
        _print_row(row)
    return rows


def _print_row(row: dict) -> None:
    print(f"\n{row['template']}  (restarts never worse than their swarm 0: {row['never_worse']})")
    print(
        f"  {'scheme':24s} {'J median':>9s} {'J worst':>9s} {'J best':>9s} "
        f"{'tune s':>7s} {'ratio':>6s} {'compile s':>9s}"
    )
    for scheme, s in row["schemes"].items():
        print(
            f"  {scheme:24s} {s['median']:9.4f} {s['worst']:9.4f} {s['best']:9.4f} "
            f"{s['tune_s']:7.2f} {s['time_ratio']:6.2f} {s['compile_s']:9.2f}"
        )


def design_rows(swarm_counts) -> list[dict]:
    from gencontrol_jax.search import DesignSettings, design

    case = gc.paper_case()
    batch = gc.uncertainty_batch(case.plant, case.scenario, PAPER_BATCH)
    rows = []
    root = Path(tempfile.mkdtemp(prefix="restarts-"))
    try:
        for k in swarm_counts:
            settings = DesignSettings(population=32, generations=20, baselines=(), swarms=k)
            walls = []
            for i in range(2):  # the first fills this tree's compilation cache
                out = root / f"swarms{k}-{i}"
                t = time.perf_counter()
                res = design(case.plant, case.scenario, run_dir=out, batch=batch, settings=settings)
                walls.append(time.perf_counter() - t)
            lineage = [(a.class_name, round(a.cost, 6)) for a in res.lineage]
            rows.append(
                {
                    "swarms": k,
                    "lineage": lineage,
                    "J": res.best.cost if res.best else None,
                    "verdict": res.best.diagnosis.verdict.text() if res.best else "",
                    "attempts": len(res.history.attempts),
                    "design_s_cold": walls[0],
                    "design_s_warm": walls[1],
                }
            )
            r = rows[-1]
            print(
                f"\ndesign, {k} swarm(s): {r['attempts']} attempts, J {r['J']:.6f}, "
                f"{r['design_s_warm']:.1f} s warm ({r['design_s_cold']:.1f} s first run)"
            )
            print("  lineage: " + " -> ".join(f"{n} {j}" for n, j in lineage))
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--swarms", type=int, default=4)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--templates", nargs="+", default=list(TEMPLATES))
    ap.add_argument("--population", type=int, default=32)
    ap.add_argument("--generations", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=2, help="timed calls after the first")
    ap.add_argument("--design", action="store_true", help="also the paper design, 1 and k")
    ap.add_argument("--out", default=str(RESULTS / "restarts.json"))
    args = ap.parse_args(argv)
    if args.swarms < 2 or args.seeds < 1:
        ap.error("--swarms must be >= 2 and --seeds >= 1")
    import jax

    report = {
        "devices": [str(d) for d in jax.local_devices()],
        "swarms": args.swarms,
        "seeds": args.seeds,
        "population": args.population,
        "generations": args.generations,
        "tune": tune_rows(
            args.templates,
            args.seeds,
            args.swarms,
            args.population,
            args.generations,
            args.repeats,
        ),
    }
    if args.design:
        report["design"] = design_rows((1, args.swarms))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"\nwritten {out}")
    return report


if __name__ == "__main__":
    gc.use_host_devices()
    main()
