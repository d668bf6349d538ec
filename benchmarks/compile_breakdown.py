"""Where a fresh process's first tune goes: tracing, lowering and XLA's backend compile.

Tunes one template on the paper case and its uncertainty batch (the main job's swarm:
population 32, 20 generations) twice in this process, with the persistent compilation
cache off, and prints both wall times (the first includes every compilation, the second
is simulation and the optimiser only) beside JAX's own compile-duration events of the
first, summed per kind (``/jax/core/compile/...``: jaxpr trace, MLIR lowering, backend
compile), with the number of programs compiled, and the programs whose backend compile
took longest, by name.

With ``--one-member-baseline N`` it measures, in 2N fresh child processes alternating,
the first evaluation of the paper case's nominal problem with the finalist check's
reference solver (diffrax Tsit5, rtol = atol = 1e-6) and with the fixed step, each a
one-member problem: simulated through a ``vmap`` of one (as before), then as the
library simulates it now (the member itself, the axis added after); it prints each
program's trace, lowering and backend compile, the first call's wall time and J's bits.

With ``--optimiser-beside-baseline N`` it runs the first measurement in 2N fresh child
processes, alternating, with the program cache on in a fresh folder (as the candidate
workers run it): the optimiser's programs (``_init``, ``_ask``, ``_tell``) compiled at
their first calls, after the scoring program (as before), then as the library compiles
them, in a thread started once the scoring program is lowered, beside its backend
compile; it prints each child's first tune and J, and the medians' ratio.

With ``--setup-baseline N`` it runs the first measurement in 2N fresh child processes,
alternating: the run's set-up programs (``pso._placeholder``, the folded key) compiled
at XLA's default level, then as the library compiles them (``pso.SETUP_OPTIONS``: LLVM's
optimisations off), and prints each child's backend compile of those programs and its
first tune, with the medians' ratio.

    python benchmarks/compile_breakdown.py [--template smc_boundary_layer]
        [--setup-baseline 3] [--one-member-baseline 3] [--optimiser-beside-baseline 3]
"""

import argparse
import json
import statistics
import subprocess
import sys
import time

import gencontrol_jax as gc

PAPER_BATCH = {"inductance": 0.3, "capacitance": 0.3, "input_voltage": 0.2}
SETUP_PROGRAMS = ("_placeholder", "_fold")


def _setup_at_default_level() -> None:
    """The set-up programs as they were before ``SETUP_OPTIONS``: XLA's default level."""
    from gencontrol_jax import _program_cache as program_cache
    from gencontrol_jax.tuning import pso

    pso._placeholder = program_cache.jit(pso._placeholder.__wrapped__)
    pso._folded_key = program_cache.jit(pso._fold)


def measure(template: str) -> dict:
    import jax
    from jax import monitoring

    durations: dict[str, list[float]] = {}
    backend: list[tuple[float, str]] = []
    recording = [True]

    def listener(event, duration, fun_name="?", **_):
        if recording[0] and event.startswith("/jax/core/compile/"):
            durations.setdefault(event, []).append(duration)
            if event.endswith("backend_compile_duration"):
                backend.append((duration, str(fun_name)))

    monitoring.register_event_duration_secs_listener(listener)
    case = gc.paper_case()
    problem = gc.Problem.build(
        *gc.uncertainty_batch(case.plant, case.scenario, PAPER_BATCH), case.objective
    )
    ctrl = gc.get_template(template).default(case.nominal_values())
    kw = dict(population=32, generations=20)
    t = time.perf_counter()
    gc.tune(problem, ctrl, key=jax.random.key(0), **kw)
    first = time.perf_counter() - t
    recording[0] = False
    t = time.perf_counter()
    res = gc.tune(problem, ctrl, key=jax.random.key(1), **kw)
    second = time.perf_counter() - t
    setup = sum(d for d, name in backend if any(f"({p})" in name for p in SETUP_PROGRAMS))
    return {
        "first_s": first,
        "second_s": second,
        "cost": float(res.cost),
        "events": durations,
        "backend_by_program": sorted(backend, reverse=True),
        "setup_backend_s": setup,
    }


def _vmap_of_one() -> None:
    """Problem.costs as before: every problem through ``jax.vmap``, a one-member one too."""
    import jax

    from gencontrol_jax.tuning.problem import Problem

    def costs(self, controller, record=False):
        member = self.member_fn(controller, record)
        return jax.vmap(member)(self.plants, self.scenarios, self._ids())

    Problem.costs = costs


def measure_one_member(template: str) -> dict:
    """The first evaluation of the nominal problem with the reference solver and with
    the fixed step: wall time, trace / lowering / backend compile, J (as hex)."""
    from jax import monitoring

    from gencontrol_jax.integrators import Diffrax

    events: list[tuple[str, float]] = []

    def listener(event, duration, fun_name="?", **_):
        if event.startswith("/jax/core/compile/") and "_evaluate" in str(fun_name):
            events.append((event.rsplit("/", 1)[-1], duration))

    monitoring.register_event_duration_secs_listener(listener)
    case = gc.paper_case()
    nominal = gc.Problem.build(case.plant, case.scenario, case.objective)
    ctrl = gc.get_template(template).default(case.nominal_values())
    out = {}
    for label, problem in (
        ("reference solver", nominal.replace(integrator=Diffrax(rtol=1e-6, atol=1e-6))),
        ("fixed step", nominal),
    ):
        events.clear()
        t = time.perf_counter()
        ev = gc.evaluate(problem, ctrl)
        wall = time.perf_counter() - t
        kinds = {k: sum(d for e, d in events if e == k) for k in {e for e, _ in events}}
        out[label] = {"first_s": wall, "J": float(ev.cost).hex(), **kinds}
    return out


def _child(template: str, variant: str, flags: list[str]) -> dict:
    """This script's ``--json`` measurement in a fresh child process (``flags``: its
    variant's), parsed."""
    out = subprocess.run(
        [sys.executable, __file__, "--template", template, "--json", *flags],
        capture_output=True,
        text=True,
    )
    if out.returncode != 0:
        raise SystemExit(f"the {variant} child failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _alternate(template: str, n: int, variants: dict, line) -> dict:
    """``n`` alternations of fresh child processes, one per variant (name -> its flags)
    in turn, so that a shared machine's drift falls on all of them; each child's
    measurement printed as it comes (``line(variant, r)``: the text); the rows by
    variant."""
    rows = {v: [] for v in variants}
    for _ in range(n):
        for variant, flags in variants.items():
            r = _child(template, variant, flags)
            rows[variant].append(r)
            print(line(variant, r), flush=True)
    return rows


def _same_j(rows: dict) -> None:
    costs = {r["cost"] for rs in rows.values() for r in rs}
    print(f"J in every child: {sorted(costs)} ({'identical' if len(costs) == 1 else 'DIFFER'})")


def one_member_baseline(template: str, n: int) -> dict:
    def line(variant, r):
        return "\n".join(
            f"{variant:17s} {label:16s} first call {x['first_s']:5.2f} s: trace "
            f"{x.get('jaxpr_trace_duration', 0):.2f}, lower "
            f"{x.get('jaxpr_to_mlir_module_duration', 0):.2f}, backend "
            f"{x.get('backend_compile_duration', 0):.2f} s; J {x['J']}"
            for label, x in r.items()
        )

    variants = {
        "vmap of one": ["--one-member", "--vmap-of-one"],
        "the member itself": ["--one-member"],
    }
    rows = _alternate(template, n, variants, line)
    for label in rows["vmap of one"][0]:
        a = statistics.median(r[label]["first_s"] for r in rows["vmap of one"])
        b = statistics.median(r[label]["first_s"] for r in rows["the member itself"])
        bits = {r[label]["J"] for rs in rows.values() for r in rs}
        same = "identical" if len(bits) == 1 else "DIFFER"
        print(f"{label}: median first call {a:.2f} -> {b:.2f} s ({b / a:.2f}); J {same}")
    return rows


def show(template: str, r: dict) -> None:
    print(
        f"{template}: first tune {r['first_s']:.2f} s, second {r['second_s']:.2f} s "
        f"(J {r['cost']:.4f})"
    )
    print(f"{'event':48s} {'programs':>8s} {'total s':>8s} {'largest s':>9s}")
    for event, ds in sorted(r["events"].items()):
        print(f"{event:48s} {len(ds):8d} {sum(ds):8.2f} {max(ds):9.2f}")
    print("longest backend compiles:")
    for d, name in r["backend_by_program"][:5]:
        print(f"  {d:6.2f} s  {name}")


def _optimiser_after_scoring() -> None:
    """The optimiser's programs compiled as before: each at its first call, after the
    scoring program's compile (nothing started beside it)."""
    from gencontrol_jax.tuning import pso

    pso._compile_optimiser_beside = lambda *args: None


def _with_program_cache() -> None:
    """The program cache on, in a fresh folder, as the candidate workers run."""
    import tempfile

    from gencontrol_jax import _program_cache as program_cache

    program_cache.enable(tempfile.mkdtemp(prefix="gencontrol-programs-"))


def optimiser_beside_baseline(template: str, n: int) -> dict:
    """A fresh process's first tune with the program cache on (as in a worker): the
    optimiser's programs compiled after the scoring program, then beside its compile."""
    variants = {
        "after scoring": ["--program-cache", "--optimiser-after"],
        "beside": ["--program-cache"],
    }
    rows = _alternate(
        template,
        n,
        variants,
        lambda variant, r: (
            f"{variant:13s} first tune {r['first_s']:.2f} s, second "
            f"{r['second_s']:.2f} s, J {r['cost']:.6f}"
        ),
    )
    med = {v: statistics.median(r["first_s"] for r in rs) for v, rs in rows.items()}
    a, b = med["after scoring"], med["beside"]
    print(f"median first tune {a:.2f} -> {b:.2f} s ({b / a:.2f})")
    _same_j(rows)
    return {"rows": rows, "medians": med}


def setup_baseline(template: str, n: int) -> dict:
    rows = _alternate(
        template,
        n,
        {"default level": ["--default-setup"], "SETUP_OPTIONS": []},
        lambda variant, r: (
            f"{variant:14s} set-up programs' backend compile "
            f"{r['setup_backend_s']:.3f} s, first tune {r['first_s']:.2f} s, J {r['cost']:.6f}"
        ),
    )
    med = {
        v: {k: statistics.median(r[k] for r in rs) for k in ("setup_backend_s", "first_s")}
        for v, rs in rows.items()
    }
    a, b = med["default level"], med["SETUP_OPTIONS"]
    print(
        f"medians: set-up compile {a['setup_backend_s']:.3f} -> {b['setup_backend_s']:.3f} s"
        f" ({b['setup_backend_s'] / a['setup_backend_s']:.2f}), first tune "
        f"{a['first_s']:.2f} -> {b['first_s']:.2f} s ({b['first_s'] / a['first_s']:.2f})"
    )
    _same_j(rows)
    return {"rows": rows, "medians": med}


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--template", default="smc_boundary_layer")
    ap.add_argument(
        "--setup-baseline",
        type=int,
        default=0,
        metavar="N",
        help="N alternations of child processes: set-up programs at XLA's "
        "default level, then as the library compiles them",
    )
    ap.add_argument(
        "--one-member-baseline",
        type=int,
        default=0,
        metavar="N",
        help="N alternations of child processes: the nominal problem's first evaluation "
        "(reference solver, fixed step) through a vmap of one, then as the library runs it",
    )
    ap.add_argument(
        "--optimiser-beside-baseline",
        type=int,
        default=0,
        metavar="N",
        help="N alternations of child processes, the program cache on (as in a worker): "
        "the optimiser's programs compiled after the scoring program, then beside it",
    )
    ap.add_argument("--program-cache", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--optimiser-after", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--one-member", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--vmap-of-one", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--default-setup", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.setup_baseline:
        return setup_baseline(args.template, args.setup_baseline)
    if args.one_member_baseline:
        return one_member_baseline(args.template, args.one_member_baseline)
    if args.one_member:
        if args.vmap_of_one:
            _vmap_of_one()
        r = measure_one_member(args.template)
        print(json.dumps(r))
        return r
    if args.optimiser_beside_baseline:
        return optimiser_beside_baseline(args.template, args.optimiser_beside_baseline)
    if args.default_setup:
        _setup_at_default_level()
    if args.program_cache:
        _with_program_cache()
    if args.optimiser_after:
        _optimiser_after_scoring()
    r = measure(args.template)
    if args.json:
        print(json.dumps({k: v for k, v in r.items() if k != "events"}))
    else:
        show(args.template, r)
    return r


if __name__ == "__main__":
    gc.use_host_devices()
    main()
