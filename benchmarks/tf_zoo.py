"""Linear plants: the continuous designer on a seeded suite of LTI tasks, beside a grid search.

Ten classes of ``--per-class`` tasks (default 50: 500 tasks): first-order stable fast /
moderate / slow, first-order unstable, first-order with dead time, second-order stable
fast / moderate / slow, second-order unstable, and order 3-5 (at least a fifth of them
open-loop unstable). Each task has a minimum phase margin, a 2 % settling-time window
``[Ts_min, Ts_max]`` (a factor 1.2-2 wide), a maximum overshoot and a steady-state error
below 2 %. The spec is drawn around a *witness*: a PI-lead placed by hand at a random
crossover for a random phase margin (up to 85 deg on unstable plants), graded with
python-control; the window and limits are set tight around what it achieves, so every
task is feasible and none is loose.

Every design is graded independently in continuous time by python-control alone from
the exported ``C(s)`` (phase margin from the exact frequency response with the dead
time as ``exp(-j w tau)``, stability and the step response with a 10th-order Pade
section, ``step_info``). The baseline, run in the same process, is a grid search over PI
and PI-lead designs (crossover x PI zero x lead phase, each checked with the same
numpy step response and frequency-domain margins) that keeps the candidate with the
largest worst-case slack. Prints the rate per class and the wall time per task of both,
and writes ``benchmarks/results/tf_zoo.json``.

    python benchmarks/tf_zoo.py [--per-class 50] [--seed 0] [--classes fo_unstable ...]
    python benchmarks/tf_zoo.py --design-loop [--per-category 10]   # the offline design loop
    python benchmarks/tf_zoo.py --per-class 4 --workers ray [--ray-workers 1 2]

``--workers ray`` (either mode) then runs every task again as a Ray task on 1 and 2
worker slots and prints tasks per minute beside the in-process rate, and whether every
row equals its in-process row (``benchmarks/across_workers.py``).
"""

import argparse
import functools
import json
import math
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import across_workers
import control
import jax
import numpy as np

import gencontrol_jax as gc
from gencontrol_jax.cases import tracking_case
from gencontrol_jax.lti.design import LinearSettings, LinearSpec, design_linear
from gencontrol_jax.plants import TransferFunctionPlant
from gencontrol_jax.search import DesignSettings, design
from gencontrol_jax.search.cluster import Workers
from gencontrol_jax.tracking import CATEGORIES, generate_cases

RESULTS = Path(__file__).parent / "results"
CLASSES = (
    "fo_fast",
    "fo_moderate",
    "fo_slow",
    "fo_unstable",
    "fo_delay",
    "so_fast",
    "so_moderate",
    "so_slow",
    "so_unstable",
    "higher",
)


# --- the tasks --------------------------------------------------------------------------


def draw_plant(cls: str, i: int, rng) -> TransferFunctionPlant:
    k = float(10 ** rng.uniform(-0.7, 1.3) * rng.choice([1.0, -1.0], p=[0.85, 0.15]))
    if cls.startswith("fo_"):
        tau = {"fo_fast": (0.01, 0.1), "fo_moderate": (0.3, 3.0), "fo_slow": (10.0, 100.0)}.get(
            cls, (0.1, 10.0)
        )
        tau = float(10 ** rng.uniform(*np.log10(tau)))
        if cls == "fo_unstable":
            return TransferFunctionPlant(num=[k], den=[tau, -1.0])
        delay = float(rng.uniform(0.1, 1.0) * tau) if cls == "fo_delay" else 0.0
        return TransferFunctionPlant(num=[k], den=[tau, 1.0], delay=delay)
    if cls.startswith("so_"):
        if cls == "so_unstable":
            tau = float(10 ** rng.uniform(-1, 1))
            return TransferFunctionPlant(
                num=[k], den=np.polymul([tau, -1.0], [tau / rng.uniform(2.0, 10.0), 1.0])
            )
        wn = {"so_fast": (10.0, 100.0), "so_moderate": (0.5, 5.0), "so_slow": (0.01, 0.1)}[cls]
        wn = float(10 ** rng.uniform(*np.log10(wn)))
        zeta = float(rng.uniform(0.2, 1.5))
        return TransferFunctionPlant(num=[k * wn * wn], den=[1.0, 2 * zeta * wn, wn * wn])
    order = int(rng.integers(3, 6))
    tau = float(10 ** rng.uniform(-1, 1))
    unstable = i % 5 == 0 or rng.uniform() < 0.1
    lags = [tau / rng.uniform(3.0, 20.0) for _ in range(order - 1)]
    den = np.array([tau, -1.0 if unstable else 1.0])
    for t in lags:
        den = np.polymul(den, [t, 1.0])
    return TransferFunctionPlant(num=[k], den=den)


def witness(plant: TransferFunctionPlant, pm_target: float, wc: float):
    """A PI-lead placed by hand: crossover ``wc``, phase for ``pm_target``."""
    sign = plant.feedback_sign()
    g = sign * plant.frequency_response(np.array([wc]))[0]
    wl = wc / 8.0
    grid = np.logspace(np.log10(wc) - 4, np.log10(wc), 300)
    ang = np.degrees(np.unwrap(np.angle(sign * plant.frequency_response(grid))))[-1]
    need = (-180.0 + pm_target - (ang - np.degrees(np.arctan(wl / wc))) + 180) % 360 - 180
    phi = np.radians(np.clip(need, 0.5, 65.0))
    alpha = (1 + np.sin(phi)) / (1 - np.sin(phi))
    wz = wc / math.sqrt(alpha)
    lead = abs((1 + 1j * wc / wz) / (1 + 1j * wc / (alpha * wz)))
    kk = sign / (abs(g) * lead * abs(1 + wl / (1j * wc)))
    num = kk * np.polymul([alpha, alpha * wz], [1.0, wl])
    den = np.polymul([1.0, alpha * wz], [1.0, 0.0])
    return num, den


def grade(plant: TransferFunctionPlant, c_num, c_den, t_end: float) -> dict:
    """python-control alone: margins (exact delay), stability and step_info (Pade 10)."""
    p = control.tf(np.asarray(plant.num) * float(np.ravel(plant.gain)[0]), plant.den)
    c = control.tf(c_num, c_den)
    w = np.logspace(-5, 5, 2500) * plant.characteristic_frequency()
    resp = (p * c)(1j * w) * np.exp(-1j * w * plant.delay)
    _, pm, *_ = control.stability_margins((np.abs(resp), np.degrees(np.unwrap(np.angle(resp))), w))
    d = control.tf(*control.pade(plant.delay, 10)) if plant.delay else 1
    loop = control.feedback(p * c * d, 1)
    stable = bool(np.all(np.real(loop.poles()) < 0))
    if not stable:
        return {"stable": False, "phase_margin": float(pm)}
    try:
        info = control.step_info(loop, T=np.linspace(0.0, t_end, 20001))
    except IndexError:  # python-control: the response never reaches 90 % in the horizon
        return {
            "stable": True,
            "phase_margin": float(pm),
            "settling_time": np.inf,
            "overshoot": np.inf,
            "steady_state_error": float(abs(1.0 - loop.dcgain())),
        }
    return {
        "stable": True,
        "phase_margin": float(pm),
        "settling_time": float(info["SettlingTime"]),
        "overshoot": float(info["Overshoot"]) / 100.0,
        "steady_state_error": float(abs(1.0 - loop.dcgain())),
    }


def passes(g: dict, spec: LinearSpec) -> bool:
    lo, hi = spec.settling_window
    return bool(
        g["stable"]
        and g["phase_margin"] >= spec.phase_margin
        and lo <= g["settling_time"] <= hi
        and g["overshoot"] <= spec.overshoot
        and g["steady_state_error"] <= spec.steady_state_error
    )


def draw_task(cls: str, i: int, rng):
    """A plant and a feasible, tight spec around a graded witness design."""
    for _ in range(50):
        plant = draw_plant(cls, i, rng)
        poles = plant.poles()
        rhp = max([p.real for p in poles if p.real > 0], default=0.0)
        w_plant = plant.characteristic_frequency()
        pm_t = float(rng.uniform(60.0, 85.0) if rhp else rng.uniform(45.0, 80.0))
        wc = float(w_plant * 10 ** rng.uniform(-0.3, 0.5))
        if rhp:
            wc = max(wc, 2.5 * rhp)
        if plant.delay:
            wc = min(wc, 0.5 / plant.delay)
        num, den = witness(plant, pm_t, wc)
        g = grade(plant, num, den, 60.0 / wc)
        if not g["stable"] or g["phase_margin"] < 30 or not np.isfinite(g["settling_time"]):
            continue
        ts = g["settling_time"]
        width = float(rng.uniform(1.2, 2.0))
        lo = ts / width ** float(rng.uniform(0.3, 0.7))
        spec = LinearSpec(
            phase_margin=float(np.floor(g["phase_margin"] - rng.uniform(0.0, 3.0))),
            settling_time=(lo, lo * width),
            overshoot=max(0.02, round(1.3 * g["overshoot"], 3)),
            steady_state_error=0.02,
        )
        return plant, spec
    raise RuntimeError(f"no feasible task drawn for class {cls}")


def tasks(per_class: int, seed: int, classes=CLASSES):
    rng = np.random.default_rng(seed)
    out = []
    last = max(CLASSES.index(c) for c in classes)  # later classes would not be kept
    for cls in CLASSES[: last + 1]:
        for i in range(per_class):
            task = draw_task(cls, i, rng)
            if cls in classes:
                out.append((cls, *task))
    return out


# --- the grid-search baseline -------------------------------------------------------------


def grid_search(plant: TransferFunctionPlant, spec: LinearSpec):
    """PI and PI-lead over crossover x PI zero x lead phase; frequency-domain margins and a
    scipy step response per candidate; the one with the largest worst slack."""
    from scipy import signal

    lo, hi = spec.settling_window
    sign = plant.feedback_sign()
    rhp = max([p.real for p in plant.poles() if p.real > 0], default=0.0)
    pn, pd = np.asarray(plant.num) * float(np.ravel(plant.gain)[0]), np.asarray(plant.den)
    dn, dd = control.pade(plant.delay, 6) if plant.delay else ([1.0], [1.0])
    best, found = (-np.inf, None), []
    t = np.linspace(0.0, 2.5 * hi, 1500)
    w = np.logspace(-5, 5, 1500) * plant.characteristic_frequency()
    for wc in np.logspace(np.log10(1.0 / hi), np.log10(20.0 / lo), 16):
        if wc < 1.5 * rhp:
            continue
        g = sign * plant.frequency_response(np.array([wc]))[0]
        for ratio in (3.0, 6.0, 12.0):
            wl = wc / ratio
            for phase in (0.0, 20.0, 40.0, 60.0):
                phi = np.radians(max(phase, 1e-3))
                alpha = (1 + np.sin(phi)) / (1 - np.sin(phi))
                wz = wc / math.sqrt(alpha)
                lead = abs((1 + 1j * wc / wz) / (1 + 1j * wc / (alpha * wz)))
                k = sign / (abs(g) * lead * abs(1 + wl / (1j * wc)))
                cn = k * np.polymul([alpha, alpha * wz], [1.0, wl])
                cd = np.polymul([1.0, alpha * wz], [1.0, 0.0])
                lw = np.polyval(cn, 1j * w) / np.polyval(cd, 1j * w) * plant.frequency_response(w)
                mag = np.abs(lw)
                cross = np.flatnonzero(np.diff(np.sign(np.log(mag))))
                if not cross.size:
                    continue
                pm = min((np.degrees(np.angle(lw[i])) % 360 - 180 for i in cross), key=abs)
                if pm >= spec.phase_margin:  # the frequency-domain check first
                    found.append((pm, cn, cd))
    for pm, cn, cd in found:  # then the time domain, for those that pass it
        num = np.polymul(np.polymul(cn, pn), dn)
        den = np.polyadd(np.polymul(np.polymul(cd, pd), dd), num)
        if np.any(np.roots(den).real >= 0):
            continue
        _, y = signal.step((num, den), T=t)
        fin = y[-1]
        out = np.flatnonzero(np.abs(y / fin - 1) >= spec.band)
        ts = t[out[-1] + 1] if out.size and out[-1] + 1 < t.size else np.inf
        os_ = max(np.max(y) - fin, 0) / fin
        s = min(
            (pm - spec.phase_margin) / 15,
            min(np.log(ts / lo), np.log(hi / ts)) / np.log(hi / lo) * 2,
            (spec.overshoot - os_) / spec.overshoot,
        )
        if s > best[0]:
            best = (s, (cn, cd))
    return best[1]


# --- the run ------------------------------------------------------------------------------


def suite_task(task, settings: LinearSettings) -> dict:
    """One task's row: the designer and the grid search, both graded by python-control."""
    cls, plant, spec = task
    _, hi = spec.settling_window
    t0 = time.perf_counter()
    d = design_linear(plant, spec, settings)
    t_design = time.perf_counter() - t0
    tfs = d.transfer_functions()
    g = grade(plant, *tfs.c, 3.0 * hi)
    t0 = time.perf_counter()
    cg = grid_search(plant, spec)
    t_grid = time.perf_counter() - t0
    gg = grade(plant, *cg, 3.0 * hi) if cg is not None else {"stable": False}
    return {
        "class": cls,
        "plant": plant.describe(),
        "spec": {
            "phase_margin": spec.phase_margin,
            "settling_time": list(spec.settling_window),
            "overshoot": spec.overshoot,
        },
        "passed": passes(g, spec),
        "library_says_met": d.met,
        "structure": d.structure,
        "graded": g,
        "design_s": t_design,
        "discrete_pm_lost": d.phase_margin_lost,
        "grid_passed": passes(gg, spec) if gg["stable"] else False,
        "grid_s": t_grid,
        "C": [list(map(float, v)) for v in tfs.c],
    }


SUITE_TIMING = ("design_s", "grid_s")  # the fields of a row that are not results


def suite_settings(args) -> LinearSettings:
    return LinearSettings(population=args.population, generations=args.generations)


def suite_rows(drawn, settings: LinearSettings) -> tuple[list[dict], float]:
    """Every task in this process (printing a line per task), and the loop's wall time."""
    rows = []
    t_all = time.perf_counter()
    for n, task in enumerate(drawn):
        row = suite_task(task, settings)
        rows.append(row)
        g, spec = row["graded"], task[2]
        print(
            f"[{n + 1:3d}] {row['class']:12s} {'PASS' if row['passed'] else 'FAIL'} "
            f"({'met' if row['library_says_met'] else 'not met'} by the library) "
            f"{row['structure']:10s} "
            f"PM {g.get('phase_margin', np.nan):5.1f} (>={spec.phase_margin:.0f}) "
            f"Ts {g.get('settling_time', np.nan):.3g} in [{spec.settling_window[0]:.3g}, "
            f"{spec.settling_window[1]:.3g}]  {row['design_s']:5.2f} s | grid "
            f"{'PASS' if row['grid_passed'] else 'FAIL'} {row['grid_s']:5.2f} s",
            flush=True,
        )
    return rows, time.perf_counter() - t_all


def run_suite(args, rows=None) -> dict:
    if rows is None:
        rows, _ = suite_rows(tasks(args.per_class, args.seed, args.classes), suite_settings(args))
    by = defaultdict(list)
    for r in rows:
        by[r["class"]].append(r)
    summary = {}
    print(f"\n{'class':12s} {'designer':>10s} {'s/task':>7s} {'grid':>10s} {'s/task':>7s}")
    for cls, rs in by.items():
        n = len(rs)
        s = {
            "n": n,
            "passed": sum(r["passed"] for r in rs),
            "grid_passed": sum(r["grid_passed"] for r in rs),
            "design_s": float(np.mean([r["design_s"] for r in rs])),
            "grid_s": float(np.mean([r["grid_s"] for r in rs])),
            "verdict_agrees": sum(r["passed"] == r["library_says_met"] for r in rs),
        }
        summary[cls] = s
        print(
            f"{cls:12s} {s['passed']:4d}/{n:<5d} {s['design_s']:7.2f} "
            f"{s['grid_passed']:4d}/{n:<5d} {s['grid_s']:7.2f}"
        )
    total = len(rows)
    ok = sum(r["passed"] for r in rows)
    gok = sum(r["grid_passed"] for r in rows)
    agree = sum(r["passed"] == r["library_says_met"] for r in rows)
    t_d = sum(r["design_s"] for r in rows)
    t_g = sum(r["grid_s"] for r in rows)
    print(
        f"{'all':12s} {ok:4d}/{total:<5d} {t_d / total:7.2f} "
        f"{gok:4d}/{total:<5d} {t_g / total:7.2f}"
    )
    print(
        f"designer: {ok / total:.1%} met, {t_d / total:.2f} s per task "
        f"(first task, with compilation: {rows[0]['design_s']:.1f} s); grid search: "
        f"{gok / total:.1%}, {t_g / total:.2f} s per task; the library's verdict agrees with "
        f"python-control's grade on {agree}/{total}"
    )
    return {
        "seed": args.seed,
        "per_class": args.per_class,
        "summary": summary,
        "rate": ok / total,
        "grid_rate": gok / total,
        "verdict_agrees": agree,
        "design_s_per_task": t_d / total,
        "grid_s_per_task": t_g / total,
        "tasks": rows,
    }


# --- the offline design loop on the older generated cases --------------------------------


def run_case(case, settings: DesignSettings, root: Path) -> dict:
    _, scenario, objective = tracking_case(case.plant, case.spec)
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


def loop_settings(args) -> DesignSettings:
    return DesignSettings(
        start="pi",
        population=args.population,
        generations=args.generations,
        max_attempts=args.max_attempts,
        extra_rounds=0,
        verify=False,
        baselines=(),
    )


def loop_task(task, settings: DesignSettings) -> dict:
    """One generated case's row in a folder of its own (a Ray task's unit)."""
    i, case = task
    with tempfile.TemporaryDirectory() as tmp:
        row = run_case(case, settings, Path(tmp) / f"case{i:02d}")
    jax.clear_caches()
    return row


def run_design_loop(args) -> dict:
    settings = loop_settings(args)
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
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-class", type=int, default=50)
    ap.add_argument("--classes", nargs="+", choices=CLASSES, default=list(CLASSES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--population", type=int, default=LinearSettings.population)
    ap.add_argument("--generations", type=int, default=LinearSettings.generations)
    ap.add_argument(
        "--design-loop",
        action="store_true",
        help="run the offline design loop (rule policy, sampled loop) instead",
    )
    ap.add_argument("--per-category", type=int, default=10, help="with --design-loop")
    ap.add_argument("--max-attempts", type=int, default=4, help="with --design-loop")
    across_workers.add_arguments(ap)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    ray = args.workers == Workers.RAY
    if args.design_loop:
        if args.population == LinearSettings.population:
            args.population = 32
        if args.generations == LinearSettings.generations:
            args.generations = 20
        out = run_design_loop(args)
        if ray:
            cases = list(enumerate(generate_cases(args.per_category, args.seed)))
            out["workers"] = across_workers.measure(
                functools.partial(loop_task, settings=loop_settings(args)),
                cases,
                out["cases"],
                out["wall_s"],
                slots=args.ray_workers,
                timing=("wall_s",),
                label=lambda t: f"{t[1].category} {t[1].kind}",
            )
        path = args.out or RESULTS / "tf_zoo_design_loop.json"
    else:
        drawn = tasks(args.per_class, args.seed, args.classes)
        settings = suite_settings(args)
        rows, wall = suite_rows(drawn, settings)
        out = run_suite(args, rows)
        if ray:
            out["workers"] = across_workers.measure(
                functools.partial(suite_task, settings=settings),
                drawn,
                rows,
                wall,
                slots=args.ray_workers,
                timing=SUITE_TIMING,
                label=lambda t: t[0],
            )
        path = args.out or RESULTS / "tf_zoo.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1, default=float))
    return out


if __name__ == "__main__":
    gc.use_host_devices()  # every core a JAX device (GENCONTROL_HOST_DEVICES=n to choose)
    main()
