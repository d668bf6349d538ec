"""Replay the recorded design conversation at the main job's settings (issue 14).

The six replies of ``tests/llm_replies/conversation/`` were written by a language model
(Claude, in a development session) to the prompts of a pool-based design run on the
paper case, and recorded once (that folder's README says how). This script replays them
through the loopback server (``tests/llm_server.py``) in a design run at the main job's
settings: ``gencontrol_jax/configs/paper_case.toml`` as ``gencontrol design`` runs it
(population 32, generations 20, the uncertainty batch, finalist verification, the
baseline templates tuned in the same run with the same budget). It checks that every
prompt of the replay is the recorded one. It prints the tree, the final J, the best
tuned template's J from the same run, their ratio and the number of rounds, and writes
``benchmarks/results/llm_conversation.json``.

The conversation was recorded in a process that left JAX at its default of one CPU
device, so that is the default here too; ``--host-devices N`` shards the swarm over N
cores as ``gencontrol design`` does (the swarm's numbers, and with them the prompts,
can then differ in the last digits).

    python benchmarks/llm_conversation.py [--run-dir DIR] [--host-devices N]
"""

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "results"
sys.path.insert(0, str(ROOT / "tests"))  # the loopback server and the recorded replies

import jax  # noqa: E402
from llm_server import FakeOpenAI, comparable, recorded_conversation  # noqa: E402

import gencontrol_jax as gc  # noqa: E402
from gencontrol_jax.config import load_config  # noqa: E402
from gencontrol_jax.search import DesignSettings, RunStore, design  # noqa: E402
from gencontrol_jax.search.llm import LLMPolicy  # noqa: E402


def replay(run_dir: Path) -> dict:
    conv = recorded_conversation()
    cfg = load_config(None)
    server = FakeOpenAI()
    server.queue += [e["queue"] for e in conv["exchanges"]]
    t0 = time.perf_counter()
    try:
        policy = LLMPolicy(
            "openai/claude-dev", api_base=server.url, api_key="none", **conv["policy"]
        )
        res = design(
            cfg.plant,
            cfg.scenario,
            run_dir=run_dir,
            policy=policy,
            batch=cfg.batch,
            objective=cfg.objective,
            settings=DesignSettings(**cfg.design),
        )
    finally:
        server.close()
    wall = time.perf_counter() - t0
    # (the order of the nominal values in the system prompt follows the process's string
    # hashing, see llm_server.comparable; everything else must be equal)
    sent = [[comparable(m["content"]) for m in r["body"]["messages"]] for r in server.requests]
    recorded = [[comparable(conv["system"]), comparable(e["prompt"])] for e in conv["exchanges"]]
    events = RunStore(run_dir).events("baseline")
    baselines = {e["template"]: e["cost"] for e in events}
    best_template = min(baselines, key=baselines.get)
    template = next(e for e in events if e["template"] == best_template)
    summary = res.best.summary
    return {
        "settings": {
            k: v for k, v in cfg.design.items() if k in ("population", "generations", "seed")
        },
        "n_candidates": conv["policy"]["n_candidates"],
        "attempts": [
            {
                "id": a.id,
                "round": a.round,
                "move": a.candidate.move,
                "parent": a.candidate.parent,
                # a candidate rejected before loading: the class its source defines
                "class": a.class_name or _class_in(a.candidate.source),
                "J": a.cost if a.ok else None,
                "failure": a.failure or None,
            }
            for a in res.history.attempts
        ],
        "lineage": [a.id for a in res.lineage],
        "stop_reason": res.stop_reason,
        "final": {
            "class": res.best.class_name,
            "J": res.best.cost,
            "verdict": res.best.diagnosis.verdict.text(),
        },
        "baselines": baselines,
        # nominal and worst-over-the-batch figures of the final design and the best template
        "figures": {
            "final": {k: _figures(summary[k]) for k in ("nominal", "batch")},
            "template": {k: _figures(template[k]) for k in ("nominal", "batch")},
        },
        "best_template": best_template,
        "best_template_J": baselines[best_template],
        "ratio": res.best.cost / baselines[best_template],
        "rounds": max(a.round for a in res.history.attempts),  # LLM rounds after the start
        "replies": len(server.requests),
        "prompts_as_recorded": sent == recorded,
        "wall_s": wall,
        "host_devices": len(jax.devices("cpu")),
        "cpu_count": os.cpu_count(),
    }


FIGURES = ("overshoot", "peak_deviation", "settling_time", "peak_current")


def _figures(summary: dict) -> dict:
    return {k: summary[k] for k in FIGURES}


def _class_in(source: str) -> str:
    m = re.search(r"^class\s+(\w+)", source or "", re.MULTILINE)
    return m.group(1) if m else "?"


def table(r: dict) -> str:
    lines = [f"{'#':>2s} {'round':>5s} {'move':7s} {'parent':>6s} {'structure':22s} {'J':>8s}"]
    for a in r["attempts"]:
        j = f"{a['J']:8.4f}" if a["J"] is not None else "rejected"
        parent = "-" if a["parent"] is None else str(a["parent"])
        lines.append(
            f"{a['id']:2d} {a['round']:5d} {a['move']:7s} {parent:>6s} {a['class']:22s} {j}"
        )
    return "\n".join(lines)


def figures_table(r: dict) -> str:
    """Nominal / worst over the batch: overshoot and peak deviation (% of the reference),
    settling time (ms), peak inductor current (A)."""
    lines = [
        f"{'':28s} {'overshoot %':>17s} {'peak dev. %':>17s} {'settling ms':>17s} "
        f"{'peak i_L A':>17s}"
    ]
    scale = {"overshoot": 100, "peak_deviation": 100, "settling_time": 1e3, "peak_current": 1}
    names = {"final": r["final"]["class"], "template": r["best_template"]}
    for who, f in r["figures"].items():
        cells = [
            f"{scale[k] * f['nominal'][k]:.3g} / {scale[k] * f['batch'][k]:.4g}" for k in FIGURES
        ]
        lines.append(f"{who + ' ' + names[who]:28s} " + " ".join(f"{c:>17s}" for c in cells))
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run-dir", type=Path, default=None, help="run folder (default: temporary)")
    ap.add_argument("--host-devices", type=int, default=None, help="JAX CPU devices")
    ap.add_argument("--out", type=Path, default=RESULTS / "llm_conversation.json")
    args = ap.parse_args(argv)
    if args.host_devices:
        gc.use_host_devices(args.host_devices)
    with tempfile.TemporaryDirectory() as tmp:
        r = replay(args.run_dir or Path(tmp) / "run")
    print(table(r))
    print()
    print(figures_table(r))
    print("(nominal/worst over the batch)")
    print()
    print(f"lineage: {' -> '.join(map(str, r['lineage']))}; stop: {r['stop_reason']}")
    print(
        "every prompt as recorded (nominal values in a canonical order): "
        + ("yes" if r["prompts_as_recorded"] else "NO")
    )
    print(
        f"final {r['final']['class']}: J = {r['final']['J']:.4f} ({r['final']['verdict']})\n"
        f"best tuned template {r['best_template']} (same run, same budget): "
        f"J = {r['best_template_J']:.4f}\n"
        f"ratio {r['ratio']:.3f} ({100 * (1 - r['ratio']):.1f} % lower) after {r['rounds']} "
        f"rounds of {r['n_candidates']} requests ({r['replies']} replies); "
        f"population {r['settings']['population']}, generations {r['settings']['generations']}; "
        f"wall {r['wall_s']:.0f} s on {r['host_devices']} JAX CPU device(s), "
        f"{r['cpu_count']} cores"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(r, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
