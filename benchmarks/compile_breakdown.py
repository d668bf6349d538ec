"""Where a fresh process's first tune goes: tracing, lowering and XLA's backend compile.

Tunes one template on the paper case and its uncertainty batch (the main job's swarm:
population 32, 20 generations) twice in this process, with the persistent compilation
cache off, and prints both wall times (the first includes every compilation, the second
is simulation and the optimiser only) beside JAX's own compile-duration events of the
first, summed per kind (``/jax/core/compile/...``: jaxpr trace, MLIR lowering, backend
compile), with the number of programs compiled.

    python benchmarks/compile_breakdown.py [--template smc_boundary_layer]
"""

import argparse
import time

import gencontrol_jax as gc

PAPER_BATCH = {"inductance": 0.3, "capacitance": 0.3, "input_voltage": 0.2}


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--template", default="smc_boundary_layer")
    args = ap.parse_args()
    import jax
    from jax import monitoring

    durations: dict[str, list[float]] = {}
    recording = [True]

    def listener(event, duration, **_):
        if recording[0] and event.startswith("/jax/core/compile/"):
            durations.setdefault(event, []).append(duration)

    monitoring.register_event_duration_secs_listener(listener)
    case = gc.paper_case()
    problem = gc.Problem.build(
        *gc.uncertainty_batch(case.plant, case.scenario, PAPER_BATCH), case.objective
    )
    ctrl = gc.get_template(args.template).default(case.nominal_values())
    kw = dict(population=32, generations=20)
    t = time.perf_counter()
    gc.tune(problem, ctrl, key=jax.random.key(0), **kw)
    first = time.perf_counter() - t
    recording[0] = False
    t = time.perf_counter()
    res = gc.tune(problem, ctrl, key=jax.random.key(1), **kw)
    second = time.perf_counter() - t
    print(f"{args.template}: first tune {first:.2f} s, second {second:.2f} s (J {res.cost:.4f})")
    print(f"{'event':48s} {'programs':>8s} {'total s':>8s} {'largest s':>9s}")
    for event, ds in sorted(durations.items()):
        print(f"{event:48s} {len(ds):8d} {sum(ds):8.2f} {max(ds):9.2f}")
    return {"first_s": first, "second_s": second, "events": durations}


if __name__ == "__main__":
    gc.use_host_devices()
    main()
