"""Closed-loop simulations per second on the paper scenario (15,000 control periods).

Measures, in one run on this machine:

- the JAX swarm cost (the tuner's hot path: one jitted ``vmap`` over the swarm,
  sharded over all local devices, each particle's J with its metrics and terms, as
  the tuner scores a generation) for swarms of 16 ... 4096 particles, with the
  compile time reported separately from the steady-state run time;
- the same for the switched (PWM) model;
- a per-particle numpy RK4 loop and a per-particle ``scipy.integrate.solve_ivp``
  loop of the same closed loop (``benchmarks/baselines.py``);
- the achieved arithmetic rate against the CPU's fp32 peak (XLA's own flop count
  of one control period, times periods and particles, over the run time);
- the design shapes (``--design-shapes``, particles x uncertainty-batch members: the
  tuner at the design loop's shape evaluates 32 particles x the paper's 9 members,
  L and C +-30 %, V_in 40-60 V corners and the nominal case), each beside a numba
  ``prange`` loop of the same closed loop over the same lanes and gains
  (``benchmarks/numba_baseline.py``, float32 and float64; skipped without numba, the
  optional ``bench`` extra) with the ratio JAX / numba, and the same swarm scored for
  J alone (``J alone/s``: the price of the metrics the tuner keeps, beside);
- compile time per structure at the design shape for a few templates
  (``--compile-templates``: the first call minus the steady-state call);
- with ``--loop-overhead``: the time of one control period on one device for a scan
  with a trivial body against the full body at the same lane count, the fixed cost of
  XLA's CPU while loop per iteration;
- with ``--against REV``: the design shapes from git revision ``REV`` (a temporary
  worktree, the environment this script was launched with) and from this tree, each
  in a child process, alternating ``--rounds`` times (best of each), and the ratio: a
  speed claim against its baseline measured in the same run (each tree's swarm cost as
  its own tuner scores a generation: J alone before a7b5271).

Prints tables and writes ``benchmarks/results/throughput.json``.

    python benchmarks/throughput.py [--sizes 16 64 256 1024 4096] [--repeats 3]
        [--design-shapes 32x1 32x9 1024x1] [--no-numba] [--loop-overhead]
        [--against REV [--rounds 3]]
"""

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import gencontrol_jax as gc
from gencontrol_jax._devices import xla_defaults
from gencontrol_jax.integrators import RK4
from gencontrol_jax.simulation import advance
from gencontrol_jax.tuning import ParameterSpace, Problem, swarm_cost
from gencontrol_jax.tuning.pso import device_mesh

sys.path.insert(0, str(Path(__file__).parent))
import revision
from baselines import numpy_loop, paper_case_inputs, scipy_loop

try:
    import numba_baseline
except ImportError:  # numba is the optional 'bench' extra
    numba_baseline = None

RESULTS = Path(__file__).parent / "results"
#: the paper's uncertainty batch (gencontrol_jax/configs/paper_case.toml): 2^3 corners + nominal
PAPER_BATCH = {"inductance": 0.3, "capacitance": 0.3, "input_voltage": 0.2}


def best_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return min(times)


def swarm(template, n, mesh):
    """``n`` particles (padded to the device count) in the unit cube, seeded by ``n``."""
    space = ParameterSpace.of(template)
    n_pad = int(np.ceil(n / mesh.size) * mesh.size)
    return space, jax.random.uniform(jax.random.key(n), (n_pad, space.dim))


def jax_throughput(problem, template, sizes, repeats, mesh, details=True):
    """The swarm cost of ``n`` particles x every member of ``problem``, per size, as the
    tuner scores a generation (``details``: every particle's metrics and terms with its
    J, from which the tuned controller's evaluation comes; ``False``: J alone)."""
    f = eqx.filter_jit(lambda z, sp, c, pr: swarm_cost(z, sp, c, pr, mesh, details=details))
    rows = []
    for n in sizes:
        space, z = swarm(template, n, mesh)
        t = time.perf_counter()
        jax.block_until_ready(f(z, space, template, problem))
        first = time.perf_counter() - t
        run = best_time(lambda z=z, sp=space: f(z, sp, template, problem), repeats)
        n_pad, members = z.shape[0], problem.batch_size
        rows.append(
            {
                "particles": n_pad,
                "members": members,
                "lanes": n_pad * members,
                "compile_s": max(first - run, 0.0),
                "run_s": run,
                "sims_per_s": n_pad * members / run,
            }
        )
    return rows


def numba_throughput(problem, template, n, mesh, repeats):
    """sims/s of the numba loop on the lanes (and gains) ``jax_throughput`` runs for ``n``,
    float32 and float64 (the first call, numba's compile, is not timed)."""
    space, z = swarm(template, n, mesh)
    args = numba_baseline.lane_inputs(problem, jax.vmap(lambda z: space.decode(z, template))(z))
    lanes = args[0].shape[0]
    rates = {}
    for name, dtype in (("float32", np.float32), ("float64", np.float64)):
        numba_baseline.closed_loop(*args, dtype=dtype)
        run = best_time(lambda dtype=dtype: numba_baseline.closed_loop(*args, dtype=dtype), repeats)
        rates[name] = lanes / run
    return rates


def parse_shape(text):
    """``"32x9"`` -> ``(32, 9)`` (particles, uncertainty-batch members: 1 or 9)."""
    try:
        particles, members = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a design shape is PARTICLESxMEMBERS, got {text!r}"
        ) from None
    if members not in (1, 9):
        raise argparse.ArgumentTypeError(
            f"members must be 1 (nominal) or 9 (the paper's batch), got {members}"
        )
    return particles, members


def design_shapes(plant, scenario, template, shapes, repeats, mesh, numba):
    """JAX and (with ``numba``) numba sims/s at each (particles, members) shape."""
    problems = {
        1: Problem.build(plant, scenario),
        9: Problem.build(*gc.uncertainty_batch(plant, scenario, PAPER_BATCH)),
    }
    rows = []
    for particles, members in shapes:
        (row,) = jax_throughput(problems[members], template, [particles], repeats, mesh)
        # the same swarm scored for J alone (what the tuner computed before it kept
        # every particle's evaluation): the cost of the details, beside
        (alone,) = jax_throughput(
            problems[members], template, [particles], repeats, mesh, details=False
        )
        row["cost_only_sims_per_s"] = alone["sims_per_s"]
        row["over_cost_only"] = row["sims_per_s"] / alone["sims_per_s"]
        if numba:
            rates = numba_throughput(problems[members], template, particles, mesh, repeats)
            row["numba_float32_sims_per_s"] = rates["float32"]
            row["numba_float64_sims_per_s"] = rates["float64"]
            row["jax_over_numba_float32"] = row["sims_per_s"] / rates["float32"]
            row["jax_over_numba_float64"] = row["sims_per_s"] / rates["float64"]
        rows.append(row)
    return rows


def compile_times(plant, scenario, nominal, names, shape, repeats, mesh):
    """Compile time (first call minus steady state) and sims/s per template at ``shape``."""
    particles, members = shape
    problem = Problem.build(
        *(gc.uncertainty_batch(plant, scenario, PAPER_BATCH) if members == 9 else (plant, scenario))
    )
    rows = []
    for name in names:
        template = gc.get_template(name).default(nominal)
        (row,) = jax_throughput(problem, template, [particles], repeats, mesh)
        rows.append({"template": name, **row})
    return rows


def xla_flags():
    return os.environ.get("XLA_FLAGS", "")


def xla_defaults_baseline(shapes, repeats):
    """The design shapes' JAX rows from a child process with XLA's defaults (each scan
    iteration's fused kernels run one by one, LLVM -O3, the MLIR fusion emitters), in
    this run."""
    env = {**os.environ, "GENCONTROL_LOOP_KERNELS": "0", "GENCONTROL_XLA_OPT_LEVEL": "3"}
    env["GENCONTROL_FUSION_EMITTERS"] = "1"  # (the child's use_host_devices adds nothing)
    env["XLA_FLAGS"] = xla_defaults(xla_flags())
    with tempfile.TemporaryDirectory() as tmp:
        rows = design_rows_of(revision.ROOT, shapes, repeats, Path(tmp) / "rows.json", env)
    return {"design_shapes": rows}


def design_rows_of(tree, shapes, repeats, out, env):
    """The design shapes' JAX rows measured by ``tree``'s own script in a child process."""
    cmd = [sys.executable, str(Path(tree) / "benchmarks" / "throughput.py"), "--design-only"]
    cmd += ["--repeats", str(repeats), "--design-shapes", *(f"{p}x{m}" for p, m in shapes)]
    subprocess.run([*cmd, "--out", str(out)], env=env, check=True, cwd=str(tree))
    return json.loads(Path(out).read_text())["design_shapes"]


def against_revision(rev, shapes, repeats, rounds):
    """The design shapes from ``rev`` and from this tree, each in a child process,
    alternating ``rounds`` times; the best sims/s of each per shape, and the shortest
    compile (the swarm program's first call less its steady state, in a fresh process)."""
    best, compile_s = {}, {}
    with revision.checkout(rev) as tree, tempfile.TemporaryDirectory() as tmp:
        trees = {
            label: (root, revision.env(root))
            for label, root in ((rev, tree), ("this", revision.ROOT))
        }
        for i in range(rounds):
            for label, (root, env) in trees.items():
                rows = design_rows_of(root, shapes, repeats, Path(tmp) / f"{i}.json", env)
                print(
                    f"  {label} round {i + 1}: "
                    + ", ".join(
                        f"{r['particles']}x{r['members']} {r['sims_per_s']:.0f}/s" for r in rows
                    ),
                    flush=True,
                )
                for r in rows:
                    key = (label, r["particles"], r["members"])
                    if key not in best or r["sims_per_s"] > best[key]["sims_per_s"]:
                        best[key] = r
                    compile_s[key] = min(compile_s.get(key, np.inf), r["compile_s"])
    return [
        {
            "particles": p,
            "members": m,
            "lanes": best[("this", p, m)]["lanes"],
            "revision": rev,
            "revision_sims_per_s": best[(rev, p, m)]["sims_per_s"],
            "this_sims_per_s": best[("this", p, m)]["sims_per_s"],
            "ratio": best[("this", p, m)]["sims_per_s"] / best[(rev, p, m)]["sims_per_s"],
            "revision_compile_s": compile_s[(rev, p, m)],
            "this_compile_s": compile_s[("this", p, m)],
            "rounds": rounds,
        }
        for p, m in shapes
    ]


def while_body_ops(hlo_text):
    """Op kinds of the largest ``while`` body in optimised HLO text (the scan over control
    periods): each fusion, copy or other non-trivial op is one kernel launch per period."""
    comps, cur = {}, None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head:
            cur = comps.setdefault(head.group(1), [])
        elif line.strip() == "}":
            cur = None
        elif cur is not None:
            cur.append(line)
    bodies = [
        re.search(r"body=%?([\w.\-]+)", line).group(1)
        for lines in comps.values()
        for line in lines
        if " while(" in line
    ]
    if not bodies:
        return {}
    body = max(bodies, key=lambda b: len(comps.get(b, ())))
    kinds = {}
    for line in comps.get(body, ()):
        op = re.search(r"\s=\s\S+\s([\w\-]+)\(", line)
        if op:
            kinds[op.group(1)] = kinds.get(op.group(1), 0) + 1
    return kinds


def loop_overhead(problem, template, lane_counts, repeats, n_periods):
    """Seconds per control period on one device: a scan with a trivial body (two state
    components per lane, one multiply-add each) against the full swarm cost."""
    f_full = eqx.filter_jit(lambda z, sp, c, pr: swarm_cost(z, sp, c, pr, None))

    @jax.jit
    def trivial(x):
        def body(carry, _):
            a, b = carry
            return (a * 0.999 + 1e-3 * b, b * 0.999 + 1e-3 * a), None

        return jax.lax.scan(body, (x, 2.0 * x), None, length=n_periods)[0]

    rows = []
    for n in lane_counts:
        particles = n // problem.batch_size
        space = ParameterSpace.of(template)
        z = jax.random.uniform(jax.random.key(n), (particles, space.dim))
        x = jnp.ones((particles * problem.batch_size,))
        jax.block_until_ready(trivial(x))
        jax.block_until_ready(f_full(z, space, template, problem))
        t_trivial = best_time(lambda x=x: trivial(x), repeats)
        t_full = best_time(lambda z=z, sp=space: f_full(z, sp, template, problem), repeats)
        compiled = f_full.lower(z, space, template, problem).compile().compiled
        ops = while_body_ops(compiled.as_text())
        trivial_ops = ("get-tuple-element", "tuple", "constant", "parameter", "bitcast")
        rows.append(
            {
                "lanes": particles * problem.batch_size,
                "body_ops": ops,
                "body_kernels": sum(v for k, v in ops.items() if k not in trivial_ops),
                "trivial_us_per_period": 1e6 * t_trivial / n_periods,
                "full_us_per_period": 1e6 * t_full / n_periods,
                "trivial_fraction": t_trivial / t_full,
            }
        )
    return rows


def flops_per_period(plant, template, scenario, n=512):
    """XLA's flop count of one control period for ``n`` particles (controller + plant)."""
    space = ParameterSpace.of(template)
    r, w = scenario.signals(0)

    def one(z, x):
        ctrl = space.decode(z, template)
        u, _ = ctrl(
            plant.measure(x, w), r, ctrl.init_state(plant.measure(x, w), r), scenario.control_period
        )
        return advance(plant, RK4(), x, jnp.clip(u, 0.0, 0.95), w, scenario.control_period)

    z = jnp.full((n, space.dim), 0.5)
    x = jnp.tile(jnp.array([4.0, 100.0]), (n, 1))
    cost = jax.jit(jax.vmap(one)).lower(z, x).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", float("nan"))) / n


def cpu_peak_gflops():
    """fp32 peak: cores x clock x lanes x 2 (FMA) x 2 FMA units (AVX-512 or AVX2)."""
    mhz, lanes = None, 8
    try:
        info = Path("/proc/cpuinfo").read_text()
        for line in info.splitlines():
            if line.startswith("cpu MHz"):
                mhz = float(line.split(":")[1])
                break
        if " avx512f" in info:
            lanes = 16
    except OSError:
        pass
    if mhz is None:
        return None, None
    return (os.cpu_count() or 1) * mhz * 1e-3 * lanes * 2 * 2, mhz


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[16, 64, 256, 1024, 4096])
    ap.add_argument("--switched-sizes", type=int, nargs="+", default=[64, 1024])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--numpy-sims", type=int, default=2)
    ap.add_argument(
        "--design-shapes",
        type=parse_shape,
        nargs="*",
        default=[(32, 1), (32, 9), (1024, 1)],
        help="PARTICLESxMEMBERS shapes (members 1 or 9) timed with JAX and numba",
    )
    ap.add_argument("--no-numba", action="store_true", help="skip the numba baseline")
    ap.add_argument(
        "--compile-templates",
        nargs="*",
        default=["smc", "adaptive_smc", "cascaded_pi"],
        help="templates whose compile time is measured at --compile-shape",
    )
    ap.add_argument("--compile-shape", type=parse_shape, default=(32, 9))
    ap.add_argument(
        "--loop-overhead",
        type=int,
        nargs="*",
        default=None,
        metavar="LANES",
        help="time a trivial scan body against the full one at these lane counts "
        "(multiples of 9, the paper batch; e.g. 36 288)",
    )
    ap.add_argument(
        "--xla-defaults-baseline",
        action="store_true",
        help="also time the design shapes in a child process with XLA's defaults "
        "(GENCONTROL_LOOP_KERNELS=0 GENCONTROL_XLA_OPT_LEVEL=3 GENCONTROL_FUSION_EMITTERS=1: "
        "each scan iteration's fused kernels run one by one, LLVM -O3, the MLIR fusion "
        "emitters) and print the ratio",
    )
    ap.add_argument(
        "--against",
        metavar="REV",
        help="also time the design shapes from git revision REV and from this tree, each "
        "in a child process, alternating --rounds times, and print the ratio",
    )
    ap.add_argument("--rounds", type=int, default=3, help="alternations for --against")
    ap.add_argument("--design-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, default=RESULTS / "throughput.json")
    args = ap.parse_args(argv)
    if args.design_only:  # the child of --xla-defaults-baseline
        plant, scenario, _ = gc.paper_case()
        template = gc.get_template("smc_boundary_layer").default(gc.nominal_values(plant, scenario))
        rows = design_shapes(
            plant, scenario, template, args.design_shapes, args.repeats, device_mesh(), False
        )
        args.out.write_text(json.dumps({"design_shapes": rows, "xla_flags": xla_flags()}))
        return rows

    plant, scenario, _ = gc.paper_case()
    nominal = gc.nominal_values(plant, scenario)
    template = gc.get_template("smc_boundary_layer").default(nominal)
    mesh = device_mesh()
    print(
        f"devices: {mesh.size} x {jax.devices()[0].platform}; "
        f"paper scenario, {scenario.n_periods} control periods per simulation"
    )

    averaged = jax_throughput(
        Problem.build(plant, scenario), template, args.sizes, args.repeats, mesh
    )
    switched_plant = gc.BoostSwitched(
        inductance=1e-3, capacitance=1100e-6, switching_frequency=20e3
    )
    switched = jax_throughput(
        Problem.build(switched_plant, scenario, integrator=RK4(substeps=2)),
        template,
        args.switched_sizes,
        args.repeats,
        mesh,
    )

    p, g, sched, x0 = paper_case_inputs(nominal, template)
    dt, n = scenario.control_period, scenario.n_periods
    t = time.perf_counter()
    for _ in range(args.numpy_sims):
        numpy_loop(p, g, sched, n, dt, x0)
    numpy_rate = args.numpy_sims / (time.perf_counter() - t)
    t = time.perf_counter()
    scipy_loop(p, g, sched, n, dt, x0)
    scipy_rate = 1.0 / (time.perf_counter() - t)

    use_numba = numba_baseline is not None and not args.no_numba
    if numba_baseline is None and not args.no_numba:
        print("numba is not installed (pip install .[bench]): no numba rows")
    design = design_shapes(
        plant, scenario, template, args.design_shapes, args.repeats, mesh, use_numba
    )
    compiles = compile_times(
        plant, scenario, nominal, args.compile_templates, args.compile_shape, args.repeats, mesh
    )
    baseline = (
        xla_defaults_baseline(args.design_shapes, args.repeats)
        if (args.xla_defaults_baseline and design)
        else None
    )
    if baseline:
        for r, b in zip(design, baseline["design_shapes"]):
            r["xla_defaults_sims_per_s"] = b["sims_per_s"]
            r["over_xla_defaults"] = r["sims_per_s"] / b["sims_per_s"]
    against = (
        against_revision(args.against, args.design_shapes, args.repeats, args.rounds)
        if args.against and args.design_shapes
        else []
    )
    overhead = []
    if args.loop_overhead:
        batch = Problem.build(*gc.uncertainty_batch(plant, scenario, PAPER_BATCH))
        overhead = loop_overhead(batch, template, args.loop_overhead, args.repeats, n)

    flops = flops_per_period(plant, template, scenario)
    peak, mhz = cpu_peak_gflops()

    print(
        f"\n{'model':9s} {'particles':>9s} {'compile s':>10s} {'run s':>8s} {'sims/s':>10s} "
        f"{'x numpy':>9s} {'x scipy':>9s} {'GFLOP/s':>8s}"
    )
    for label, rows in (("averaged", averaged), ("switched", switched)):
        for r in rows:
            r["speedup_vs_numpy"] = r["sims_per_s"] / numpy_rate
            r["speedup_vs_scipy"] = r["sims_per_s"] / scipy_rate
            if label == "averaged":
                r["gflops"] = flops * n * r["sims_per_s"] * 1e-9
            print(
                f"{label:9s} {r['particles']:9d} {r['compile_s']:10.2f} {r['run_s']:8.3f} "
                f"{r['sims_per_s']:10.0f} {r['speedup_vs_numpy']:9.0f} "
                f"{r['speedup_vs_scipy']:9.0f} {r.get('gflops', float('nan')):8.1f}"
            )
    print(f"{'numpy':9s} {1:9d} {'':>10s} {1 / numpy_rate:8.3f} {numpy_rate:10.2f}")
    print(f"{'scipy':9s} {1:9d} {'':>10s} {1 / scipy_rate:8.3f} {scipy_rate:10.2f}")
    if design:
        dtype = np.dtype(jnp.result_type(float)).name
        print(
            f"\ndesign shape (particles x batch members), JAX {dtype} swarm cost as the "
            "tuner scores a generation (J with every particle's metrics) beside numba "
            "prange over the same lanes and gains, and the swarm scored for J alone"
        )
        print(
            f"{'shape':>8s} {'lanes':>6s} {'JAX sims/s':>11s} {'numba f32':>10s} "
            f"{'JAX/numba':>10s} {'numba f64':>10s} {'JAX/numba':>10s} {'compile s':>10s} "
            f"{'J alone/s':>10s} {'ratio':>6s}"
        )
        for r in design:
            shape = f"{r['particles']}x{r['members']}"
            numba_cols = (
                f"{r['numba_float32_sims_per_s']:10.0f} {r['jax_over_numba_float32']:9.2f}x "
                f"{r['numba_float64_sims_per_s']:10.0f} {r['jax_over_numba_float64']:9.2f}x"
                if "numba_float32_sims_per_s" in r
                else f"{'-':>10s} {'-':>10s} {'-':>10s} {'-':>10s}"
            )
            print(
                f"{shape:>8s} {r['lanes']:6d} {r['sims_per_s']:11.0f} {numba_cols} "
                f"{r['compile_s']:10.2f} {r['cost_only_sims_per_s']:10.0f} "
                f"{r['over_cost_only']:5.2f}x"
            )
        if baseline:
            print("\nthe same shapes with XLA's defaults (loop kernels one by one, -O3)")
            print(f"{'shape':>8s} {'gencontrol':>11s} {'XLA default':>11s} {'ratio':>7s}")
            for r in design:
                shape = f"{r['particles']}x{r['members']}"
                print(
                    f"{shape:>8s} {r['sims_per_s']:11.0f} "
                    f"{r['xla_defaults_sims_per_s']:11.0f} "
                    f"{r['over_xla_defaults']:6.2f}x"
                )
    if against:
        print(
            f"\nthe design shapes against {args.against} (child processes, alternating, "
            f"best of {args.rounds} each; each tree's swarm cost as its tuner scores a "
            "generation: J alone before a7b5271, with every particle's metrics since)"
        )
        print(
            f"{'shape':>8s} {args.against[:12]:>12s} {'this tree':>10s} {'ratio':>7s}"
            f" {'compile s: ' + args.against[:8]:>19s} {'this':>6s}"
        )
        for r in against:
            print(
                f"{r['particles']}x{r['members']:<6d}"[:8].rjust(8)
                + f" {r['revision_sims_per_s']:12.0f} {r['this_sims_per_s']:10.0f} "
                f"{r['ratio']:6.2f}x {r['revision_compile_s']:19.2f} {r['this_compile_s']:6.2f}"
            )
    if compiles:
        particles, members = args.compile_shape
        print(f"\ncompile time per structure at {particles}x{members} (first call - steady state)")
        print(f"{'template':>14s} {'compile s':>10s} {'run s':>8s} {'sims/s':>9s}")
        for r in compiles:
            print(
                f"{r['template']:>14s} {r['compile_s']:10.2f} {r['run_s']:8.3f} "
                f"{r['sims_per_s']:9.0f}"
            )
    if overhead:
        print("\none control period on one device: trivial scan body vs the full swarm cost")
        print(
            f"{'lanes':>6s} {'trivial us':>11s} {'full us':>9s} {'trivial/full':>13s} "
            f"{'kernels/period':>15s}"
        )
        for r in overhead:
            print(
                f"{r['lanes']:6d} {r['trivial_us_per_period']:11.2f} "
                f"{r['full_us_per_period']:9.2f} {r['trivial_fraction']:13.2f} "
                f"{r['body_kernels']:15d}"
            )
    best = max(r.get("gflops", 0.0) for r in averaged)
    if peak:
        print(
            f"\nXLA counts {flops:.0f} flop per particle per control period; best "
            f"{best:.1f} GFLOP/s = {100 * best / peak:.1f} % of the fp32 peak "
            f"{peak:.0f} GFLOP/s ({os.cpu_count()} cores x {mhz:.0f} MHz x FMA x vector lanes)"
        )

    args.out.parent.mkdir(parents=True, exist_ok=True)
    report = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "devices": mesh.size,
            "backend": jax.devices()[0].platform,
            "jax": jax.__version__,
            "cpu_mhz": mhz,
            "fp32_peak_gflops": peak,
            "xla_flags": xla_flags(),
        },
        "scenario": {"control_periods": n, "controller": "smc_boundary_layer"},
        "averaged": averaged,
        "switched": switched,
        "numpy_sims_per_s": numpy_rate,
        "scipy_sims_per_s": scipy_rate,
        "flops_per_particle_period": flops,
        "design_shapes": design,
        "compile_per_structure": {
            "shape": list(args.compile_shape),
            "rows": compiles,
        },
        "loop_overhead": overhead,
        "against": against,
    }
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    gc.use_host_devices()  # every core a JAX device (GENCONTROL_HOST_DEVICES=n to choose)
    main()
