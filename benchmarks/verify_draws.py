"""The best design of a run folder on many seeded plant draws (verification at scale).

    python benchmarks/verify_draws.py runs/paper [--draws 2000] [--chunk 500]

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
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = gc.verify_run(
        args.run_dir, PAPER_RANGES, draws=args.draws, chunk=args.chunk, seed=args.seed
    )
    print(res.report())
    print(f"whole job: {time.perf_counter() - t0:.1f} s")
    return res


if __name__ == "__main__":
    gc.use_host_devices()
    main()
