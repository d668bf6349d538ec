"""The best design of a run folder on many seeded plant draws (verification at scale).

    python benchmarks/verify_draws.py runs/paper [--draws 2000] [--chunk 500]

Across processes or hosts (one command per process; the draws are split by chunk and
gathered, every process prints the same result, process 0 prints it):

    python benchmarks/verify_draws.py runs/paper --draws 10000 \
        --coordinator HEAD:12355 --num-processes 2 --process-id 0   # on the first host
    python benchmarks/verify_draws.py runs/paper --draws 10000 \
        --coordinator HEAD:12355 --num-processes 2 --process-id 1   # on the second

In that mode the design is loaded into this process with :func:`load_best` (the
capability checker only, no worker process: the processes must reach each other over
the network, which the workers' sandbox forbids), so use it for designs you trust.

Runs :func:`gencontrol_jax.verify_run` (the design is evaluated in a worker process) on
the paper's uncertainty ranges (L and C +-30 %, V_in 40-60 V) and prints the report:
pass fraction with its 95 % bound, the worst value of each limited quantity, the worst
draws. The wall time is the whole job (worker start, draw building, compile, simulation).
"""

import argparse
import time

import gencontrol_jax as gc

PAPER_RANGES = {"inductance": 0.3, "capacitance": 0.3, "input_voltage": (40.0, 60.0)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--draws", type=int, default=2000)
    ap.add_argument("--chunk", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--coordinator", help="HOST:PORT of process 0 (jax.distributed)")
    ap.add_argument("--num-processes", type=int, default=1)
    ap.add_argument("--process-id", type=int, default=0)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    if args.coordinator:
        res = _distributed(args)
    else:
        res = gc.verify_run(
            args.run_dir, PAPER_RANGES, draws=args.draws, chunk=args.chunk, seed=args.seed
        )
    if args.process_id == 0:
        print(res.report())
        print(f"whole job: {time.perf_counter() - t0:.1f} s")
    return res


def _distributed(args):
    import jax

    from gencontrol_jax.search import RunStore, load_best

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        args.coordinator, num_processes=args.num_processes, process_id=args.process_id
    )
    problem = RunStore(args.run_dir).problem()["nominal"]
    return gc.verify_draws(
        problem,
        load_best(args.run_dir),
        PAPER_RANGES,
        draws=args.draws,
        chunk=args.chunk,
        seed=args.seed,
    )


if __name__ == "__main__":
    gc.use_host_devices()
    main()
