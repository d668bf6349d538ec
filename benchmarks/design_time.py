"""Where the main job's time goes: the paper-case design, broken down from its event log.

Runs the README's main job (offline rule policy, the paper case's config: 4 attempts,
finalist verification; ``--report`` adds the baselines and the report) and prints the
wall time of each phase, measured from the events the run logs as it goes:

- worker start + check: from an attempt's proposal to its check (interpreter, JAX,
  problem load when the pool had no warm worker; the candidate's load and first step);
- tune: the PSO runs (compile included; a near miss's second swarm too), as the worker
  measured them; ``second swarms``: the part of it that near misses' second swarms took;
- verification: the finalist checks (switched model, reference solver, agreement);
- evaluation: the rest of the attempt (scoring the tuned controller, diagnosis);
- ``(trace)``, ``(compile)``, ``(load)``: the part of the four above that
  the tuned attempts' workers spent getting their programs (tracing and lowering; XLA's
  compile; reading and loading a stored one), from the ``tuned`` events (an attempt
  that failed its check or its tuning reports none; threads' seconds: a compile in one
  thread may overlap tracing in another);
- baselines and report (with ``--report``): ``baselines`` is the wait for the comparison
  templates after the last round (tuned beside the rounds, 0 when they finished first);
- ``core_s`` and ``cpu busy``: the machine's CPU time during the design, every process's
  (``/proc/stat``; the candidate workers' imports, compiles and simulations), in
  core-seconds and as a share of all cores.

With ``--cold-and-warm`` it runs the design twice in one invocation with a fresh
persistent compilation cache: first cold (every structure compiled), then warm (the
compiled programs loaded from the cache, as on a second run on the same machine), and
prints both breakdowns side by side with their ratio.

With ``--xla-defaults-baseline`` it runs the design twice, each with a fresh cache: first
with XLA's own defaults in the candidate workers (each simulation loop's fused kernels
run one by one, LLVM at -O3, the MLIR fusion emitters: ``XLA_FLAGS`` less what
:func:`gencontrol_jax._devices.xla_defaults` undoes), then as
:func:`gencontrol_jax.use_host_devices` sets them up (each loop one kernel, the older
fusion emitters).

With ``--against REV`` (and ``--cold-and-warm``) it first runs the same measurement
from git revision ``REV`` (a temporary worktree, in a child process started from the
environment this script was launched with),
then from this tree, and prints each phase of both with the ratio: a speed change
measured beside its baseline in one invocation, with both lineages compared. With
``--rounds N`` (N >= 2) both trees run in child processes, alternating (REV, this, REV,
this, ...) N times, each a cold and a warm design on a fresh cache; it prints every
round's design phase and the median of the rounds' ratios (this / REV, each round's pair
run back to back), so that drift of a shared machine falls on both trees.

With ``--command`` it times the README's main command itself, ``gencontrol design --out
DIR`` (``--no-report`` with ``--command-args``), as a user waits for it: a child process
from start to exit, its interpreter start and imports included; the phases come from its
event log (``start-up``: from the command's start to its run's first event). On a fresh
compilation cache it runs once to fill it, then ``--repeat`` times warm. With ``--against
REV`` the same from a worktree of ``REV`` (its code on ``PYTHONPATH``, the launch
environment: each tree's command adds its own XLA flags),
the two trees' warm runs alternating (REV, this, REV, this, ...) so that drift of a
shared machine falls on both. Writes ``benchmarks/results/design_time_command.json``.

Otherwise it writes ``benchmarks/results/design_time.json``.

    python benchmarks/design_time.py [--report] [--cold-and-warm | --xla-defaults-baseline]
        [--cold-and-warm --against REV [--rounds N]] [--out runs/design_time]
    python benchmarks/design_time.py --command [--against REV] [--repeat 2]
        [--command-args="--no-report"]
"""

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gencontrol_jax as gc
from gencontrol_jax._devices import xla_defaults
from gencontrol_jax.config import load_config
from gencontrol_jax.search import DesignSettings, design

sys.path.insert(0, str(Path(__file__).parent))
import revision

RESULTS = Path(__file__).parent / "results"


def breakdown(events: list[dict]) -> dict:
    t0 = events[0]["time"]
    by_id: dict[int, dict] = {}
    out = dict.fromkeys(("check", "tune", "second swarms", "verification", "evaluation"), 0.0)
    for e in events:
        if "id" in e and e["type"] in ("proposal", "check", "tuned", "verification", "retuned"):
            by_id.setdefault(e["id"], {})[e["type"]] = e
    for a in by_id.values():
        if "proposal" in a and "check" in a:
            out["check"] += a["check"]["time"] - a["proposal"]["time"]
        if "tuned" in a and "check" in a:
            # a near miss's second swarm is tuning too; "tuned" carries the kept swarm's
            # time, so with a retune both swarms come from "retuned" (older logs lack the
            # first one's time there: the kept one's counted twice, as they were)
            retune = a.get("retuned", {})
            first = retune.get("first_tune_s", a["tuned"]["tune_s"])
            tune = first + retune.get("tune_s", 0.0)
            verify = a.get("verification", {}).get("seconds", 0.0)
            out["tune"] += tune
            out["second swarms"] += retune.get("tune_s", 0.0)  # (a part of tune)
            out["verification"] += verify
            out["evaluation"] += a["tuned"]["time"] - a["check"]["time"] - tune - verify
    # the part of check, tune, verification and evaluation that the attempts' workers
    # spent getting programs (older logs lack these: 0); threads' seconds, may overlap
    for k in ("trace", "compile", "load"):
        out[f"({k})"] = sum(
            a["tuned"].get("programs", {}).get("seconds", {}).get(k, 0.0)
            for a in by_id.values()
            if "tuned" in a
        )
    rounds = [e for e in events if e["type"] == "round_done"]
    base = [e for e in events if e["type"] == "baseline"]
    out["design"] = (rounds[-1]["time"] if rounds else events[-1]["time"]) - t0
    if base:  # the wait for them after the rounds (tuned beside the rounds: 0 if done)
        out["baselines"] = max(0.0, base[-1]["time"] - (rounds[-1]["time"] if rounds else t0))
    out["total"] = events[-1]["time"] - t0
    return out


def programs(events: list[dict]) -> dict:
    """How the attempts got their programs (the ``tuned`` events' counts): loaded from
    the program cache, compiled (traced), or uncached (eqx.filter_jit)."""
    out = {"loaded": 0, "compiled": 0, "uncached": 0}
    for e in events:
        if e["type"] == "tuned":
            for k, v in e.get("programs", {}).items():
                if isinstance(v, int):
                    out[k] = out.get(k, 0) + v
    return out


def cpu_jiffies() -> tuple[int, int] | None:
    """``(busy, total)`` jiffies of the machine's CPUs so far (``/proc/stat``; ``None``
    where there is none): every process's work, the candidate workers' too."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


def run_once(cfg, out: Path, report: bool) -> dict:
    if out.exists():
        shutil.rmtree(out)
    settings = DesignSettings(**{**cfg.design, **({} if report else {"baselines": ()})})
    cpu0 = cpu_jiffies()
    t0 = time.perf_counter()
    res = design(
        cfg.plant,
        cfg.scenario,
        run_dir=out,
        batch=cfg.batch,
        objective=cfg.objective,
        settings=settings,
        extra_config={"config": cfg.raw},
        implementation=cfg.implementation,
    )
    t_design = time.perf_counter() - t0
    cpu1 = cpu_jiffies()
    t_report = 0.0
    if report:
        from gencontrol_jax.report import build_report

        t1 = time.perf_counter()
        build_report(out)
        t_report = time.perf_counter() - t1
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    row = breakdown(events)
    row.update(wall_design=t_design, report=t_report, wall=t_design + t_report)
    if cpu0 and cpu1 and cpu1[1] > cpu0[1]:
        # the machine's cores busy during the design (all processes), and that work in
        # core-seconds: a run that keeps every core busy gains only from less work
        busy = (cpu1[0] - cpu0[0]) / (cpu1[1] - cpu0[1])
        row["cpu_busy"] = f"{100 * busy:.0f} % of {os.cpu_count()} cores"
        row["core_s"] = busy * (os.cpu_count() or 1) * t_design
    row["programs"] = programs(events)
    row["lineage"] = [(a.class_name, round(a.cost, 6)) for a in res.lineage]
    row["verdict"] = res.best.diagnosis.verdict.text() if res.best else None
    return row


def run_command(tree: Path, out: Path, cache: Path, extra: list[str]) -> dict:
    """The main command from ``tree``'s code in a child process: its wall time and the
    breakdown of its event log."""
    if out.exists():
        shutil.rmtree(out)
    env = revision.env(tree, GENCONTROL_COMPILATION_CACHE=str(cache))
    cmd = [sys.executable, "-m", "gencontrol_jax.cli", "design", "--out", str(out), *extra]
    t0 = time.time()
    done = subprocess.run(cmd, env=env, cwd=str(tree), capture_output=True, text=True)
    wall = time.time() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stdout}\n{done.stderr}")
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    row = {"start-up": events[0]["time"] - t0, **breakdown(events)}
    row["after the run"] = wall - (events[-1]["time"] - t0)  # the report, the exit
    row["wall"] = wall
    lines = [x for x in done.stdout.splitlines() if x.startswith("lineage: ")]
    row["lineage"] = lines[0][len("lineage: ") :] if lines else None
    return row


def command_times(args, out: Path) -> dict:
    """``--command``: the main command timed cold, then warm ``--repeat`` times, from this
    tree and (``--against``) a worktree of another revision, alternating."""
    extra = args.command_args.split() if args.command_args else []
    root = Path(__file__).resolve().parents[1]
    trees = {"this": root}
    scratch = Path(tempfile.mkdtemp(prefix="gencontrol-cmd-"))
    with contextlib.ExitStack() as stack:
        stack.callback(shutil.rmtree, scratch, ignore_errors=True)
        if args.against:
            trees = {args.against: stack.enter_context(revision.checkout(args.against))}
            trees["this"] = root
        caches = {label: scratch / f"cache-{i}" for i, label in enumerate(trees)}
        runs: dict[str, list[dict]] = {label: [] for label in trees}
        for label, tree in trees.items():
            print(f"{label}: filling a fresh cache", flush=True)
            runs[label].append(run_command(tree, out / label, caches[label], extra))
        for i in range(args.repeat):
            for label, tree in trees.items():
                runs[label].append(run_command(tree, out / label, caches[label], extra))
                print(f"{label} warm {i + 1}: {runs[label][-1]['wall']:.1f} s", flush=True)
    keys = [k for k, v in runs["this"][0].items() if isinstance(v, float)]
    head = "".join(
        f" {label + (' cold' if j == 0 else f' w{j}'):>12s}"
        for label in runs
        for j in range(len(runs[label]))
    )
    print(f"{'phase':14s}{head}")
    for k in keys:
        print(
            f"{k:14s}" + "".join(f" {r.get(k, 0.0):12.1f}" for label in runs for r in runs[label])
        )
    result = {"command": ["gencontrol", "design", "--out", "DIR", *extra], "runs": runs}
    if args.against:
        base = [r["wall"] for r in runs[args.against][1:]]
        mine = [r["wall"] for r in runs["this"][1:]]
        ratio = (sum(mine) / len(mine)) / (sum(base) / len(base))
        same = all(
            r["lineage"] == runs["this"][0]["lineage"] for label in runs for r in runs[label]
        )
        print(
            f"warm wall, mean: {args.against} {sum(base) / len(base):.1f} s, this "
            f"{sum(mine) / len(mine):.1f} s, ratio {ratio:.2f}; lineage "
            f"{'identical' if same else 'DIFFERS'}: {runs['this'][0]['lineage']}"
        )
        result.update(ratio_warm_wall=ratio, identical_lineage=same)
    return result


def compare(a: dict, b: dict, labels: tuple[str, str]) -> dict:
    """Print two breakdowns side by side with their ratio ``b / a``."""
    print(f"{'phase':14s} {labels[0]:>10s} {labels[1]:>10s} {'ratio':>7s}")
    for k, v in a.items():
        if isinstance(v, float):
            ratio = b[k] / v if v > 0 else float("nan")
            print(f"{k:14s} {v:10.1f} {b[k]:10.1f} {ratio:7.2f}")
    if "cpu_busy" in a and "cpu_busy" in b:
        print(f"{'cpu busy':14s} {a['cpu_busy']}  {labels[1]}: {b['cpu_busy']}")
    if "programs" in a and "programs" in b:
        print(f"{'programs':14s} {a['programs']}  {labels[1]}: {b['programs']}")
    same = [list(x) for x in a["lineage"]] == [list(x) for x in b["lineage"]]  # JSON or tuples
    print(f"lineage        {a['lineage']} ({labels[1]}: {'identical' if same else 'DIFFERS'})")
    print(f"verdict        {a['verdict']}")
    return {"identical_lineage": same}


def fresh_cache() -> Path:
    cache = Path(tempfile.mkdtemp(prefix="gencontrol-xla-"))
    os.environ["GENCONTROL_COMPILATION_CACHE"] = str(cache)  # read by every worker
    return cache


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", action="store_true", help="also tune the baselines and report")
    ap.add_argument(
        "--cold-and-warm",
        action="store_true",
        help="two runs with a fresh compilation cache: cold, then warm",
    )
    ap.add_argument(
        "--xla-defaults-baseline",
        action="store_true",
        help="two runs, fresh caches: XLA's defaults in the workers, then use_host_devices' flags",
    )
    ap.add_argument(
        "--against",
        metavar="REV",
        help="first measure git revision REV the same way (temporary worktree), then this tree",
    )
    ap.add_argument(
        "--command",
        action="store_true",
        help="time the README's main command (gencontrol design) in child processes",
    )
    ap.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="alternations of REV and this tree, each in a child process (--against)",
    )
    ap.add_argument("--repeat", type=int, default=2, help="warm runs per tree (--command)")
    ap.add_argument("--command-args", default="", help="extra arguments (--command)")
    ap.add_argument("--out", default="runs/design_time")
    args = ap.parse_args()
    out = Path(args.out)
    if args.command:
        if args.repeat < 1:
            ap.error("--repeat takes a whole number >= 1 (the warm runs per tree)")
        result = command_times(args, out.resolve())
        RESULTS.mkdir(exist_ok=True)
        (RESULTS / "design_time_command.json").write_text(json.dumps(result, indent=2))
        return
    cfg = load_config()
    if args.against:
        if not args.cold_and_warm or args.xla_defaults_baseline:
            # (plain runs would share the machine's cache: the second warmed by the first)
            ap.error("--against takes a --cold-and-warm measurement (fresh caches each)")
        if args.rounds < 1:
            ap.error("--rounds takes a whole number >= 1 (the alternations of the two trees)")
        if args.rounds > 1:
            result = alternate(args.against, out.resolve(), args)
            RESULTS.mkdir(exist_ok=True)
            (RESULTS / "design_time.json").write_text(json.dumps(result, indent=2))
            return
        base = measure_revision(args.against, (out / "against").resolve(), args)
    if args.xla_defaults_baseline:
        flags = os.environ.get("XLA_FLAGS", "")
        runs = {}
        for label, worker_flags in (
            ("xla_defaults", xla_defaults(flags)),
            ("gencontrol", flags),
        ):
            os.environ["XLA_FLAGS"] = worker_flags  # what the candidate workers start with
            cache = fresh_cache()
            runs[label] = run_once(cfg, out / label, args.report)
            shutil.rmtree(cache, ignore_errors=True)
        os.environ["XLA_FLAGS"] = flags
        result = {
            **runs,
            **compare(runs["xla_defaults"], runs["gencontrol"], ("XLA default", "gencontrol")),
        }
        result["worker_xla_flags"] = {"xla_defaults": xla_defaults(flags), "gencontrol": flags}
    elif not args.cold_and_warm:
        row = run_once(cfg, out, args.report)
        for k, v in row.items():
            print(f"{k:14s} {v:8.1f} s" if isinstance(v, float) else f"{k:14s} {v}")
        result = row
    else:
        cache = fresh_cache()
        cold = run_once(cfg, out / "cold", args.report)
        warm = run_once(cfg, out / "warm", args.report)
        shutil.rmtree(cache, ignore_errors=True)
        result = {"cold": cold, "warm": warm, **compare(cold, warm, ("cold", "warm"))}
    if args.against:
        mine = result
        result = {"this_tree": mine, "against": {"revision": args.against, **base}}
        for key in ("cold", "warm"):
            print(f"\n{key}: {args.against} against this tree")
            result[f"ratio_{key}"] = compare(base[key], mine[key], (args.against, "this"))
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "design_time.json").write_text(json.dumps(result, indent=2))


def measure_revision(rev: str, out: Path, args) -> dict:
    """This script's measurement run from a worktree of ``rev`` (its own code, this
    environment); returns the JSON it wrote."""
    with revision.checkout(rev) as tree:
        return measure_tree(tree, rev, out, args)


def measure_tree(tree: Path, label: str, out: Path, args, quiet: bool = False) -> dict:
    """``tree``'s own ``--cold-and-warm`` measurement in a child process (its code, the
    environment this script was launched with); the JSON it wrote."""
    cmd = [sys.executable, str(tree / "benchmarks" / "design_time.py"), "--out", str(out)]
    cmd += ["--cold-and-warm"]
    cmd += ["--report"] if args.report else []
    print(f"measuring {label} ({' '.join(cmd[1:])})", flush=True)
    output = subprocess.DEVNULL if quiet else None
    subprocess.run(cmd, check=True, env=revision.env(tree), cwd=str(tree), stdout=output)
    return json.loads((tree / "benchmarks" / "results" / "design_time.json").read_text())


def alternate(rev: str, out: Path, args) -> dict:
    """``--against REV --rounds N``: ``REV`` and this tree, each measured by its own
    script in a child process, alternating ``N`` times; every round's cold and warm
    design phase, each tree's median, and the median of the rounds' ratios."""
    root = Path(__file__).resolve().parents[1]
    runs: dict[str, list[dict]] = {rev: [], "this": []}
    # (this tree's child writes its results file, which this process rewrites at the end)
    with revision.checkout(rev) as tree:
        for i in range(args.rounds):
            for label, t in ((rev, tree), ("this", root)):
                tag = "against" if label == rev else "this"
                runs[label].append(measure_tree(t, label, out / f"{tag}-{i}", args, quiet=True))
                row = runs[label][-1]
                print(
                    f"round {i + 1} {label}: design cold {row['cold']['design']:.1f} s, "
                    f"warm {row['warm']['design']:.1f} s",
                    flush=True,
                )
    result: dict = {"revision": rev, "rounds": args.rounds, "runs": runs}
    print(f"\n{'design phase, s':18s} {rev:>12s} {'this':>12s} {'ratio':>7s}")
    for key in ("cold", "warm"):
        base = [r[key]["design"] for r in runs[rev]]
        mine = [r[key]["design"] for r in runs["this"]]
        ratios = [m / b for m, b in zip(mine, base)]
        each = ", ".join(f"{x:.2f}" for x in ratios)
        mid = statistics.median
        print(
            f"{key + ', median':18s} {mid(base):12.1f} {mid(mine):12.1f} "
            f"{mid(ratios):7.2f}  (rounds' ratios: {each})"
        )
        result[f"{key}_design_s"] = {rev: base, "this": mine}
        result[f"median_ratio_{key}"] = statistics.median(ratios)
    lineages = [
        [list(x) for x in r[key]["lineage"]]
        for label in runs
        for r in runs[label]
        for key in ("cold", "warm")
    ]
    same = all(x == lineages[0] for x in lineages)
    print(f"lineage {lineages[0]}: {'identical in every run' if same else 'DIFFERS between runs'}")
    result["identical_lineage"] = same
    return result


if __name__ == "__main__":
    gc.use_host_devices()  # every core a JAX device (GENCONTROL_HOST_DEVICES=n to choose)
    main()
