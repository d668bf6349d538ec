"""Closed-loop simulations per second on the paper scenario (15,000 control periods).

Measures, in one run on this machine:

- the JAX swarm cost (the tuner's hot path: one jitted ``vmap`` over the swarm,
  sharded over all local devices) for swarms of 16 ... 4096 particles, with the
  compile time reported separately from the steady-state run time;
- the same for the switched (PWM) model;
- a per-particle numpy RK4 loop and a per-particle ``scipy.integrate.solve_ivp``
  loop of the same closed loop (``benchmarks/baselines.py``);
- the achieved arithmetic rate against the CPU's fp32 peak (XLA's own flop count
  of one control period, times periods and particles, over the run time).

Prints a table and writes ``benchmarks/results/throughput.json``.

    python benchmarks/throughput.py [--sizes 16 64 256 1024 4096] [--repeats 3]
"""

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import gencontrol_jax as gc
from gencontrol_jax.integrators import RK4
from gencontrol_jax.simulate import advance
from gencontrol_jax.tuning import ParameterSpace, Problem, swarm_cost
from gencontrol_jax.tuning.pso import device_mesh

sys.path.insert(0, str(Path(__file__).parent))
from baselines import numpy_loop, paper_case_inputs, scipy_loop

RESULTS = Path(__file__).parent / "results"


def best_time(fn, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return min(times)


def jax_throughput(problem, template, sizes, repeats, mesh):
    space = ParameterSpace.of(template)
    f = eqx.filter_jit(lambda z, sp, c, pr: swarm_cost(z, sp, c, pr, mesh))
    rows = []
    for n in sizes:
        n_pad = int(np.ceil(n / mesh.size) * mesh.size)
        z = jax.random.uniform(jax.random.key(n), (n_pad, space.dim))
        t = time.perf_counter()
        jax.block_until_ready(f(z, space, template, problem))
        first = time.perf_counter() - t
        run = best_time(lambda z=z: f(z, space, template, problem), repeats)
        rows.append(
            {
                "particles": n_pad,
                "compile_s": max(first - run, 0.0),
                "run_s": run,
                "sims_per_s": n_pad / run,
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
    ap.add_argument("--out", type=Path, default=RESULTS / "throughput.json")
    args = ap.parse_args(argv)

    plant, scenario = gc.paper_case()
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
        },
        "scenario": {"control_periods": n, "controller": "smc_boundary_layer"},
        "averaged": averaged,
        "switched": switched,
        "numpy_sims_per_s": numpy_rate,
        "scipy_sims_per_s": scipy_rate,
        "flops_per_particle_period": flops,
    }
    args.out.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    gc.use_host_devices()  # every core a JAX device (GENCONTROL_HOST_DEVICES=n to choose)
    main()
