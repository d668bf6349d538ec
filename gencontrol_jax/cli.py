"""Command line: ``gencontrol design | linear | report | simulate | export | bench | templates``.

``gencontrol design`` runs the bi-level design loop on a TOML config (default: the
paper's boost case, ``gencontrol_jax/configs/paper_case.toml``), offline with the rule
policy unless ``--llm MODEL`` (or ``[llm] model``) is given, writes a run folder that
``--resume`` continues, and builds its report. Bad input exits with status 2 and one
line naming the problem. Every CPU core is a JAX device (``GENCONTROL_HOST_DEVICES=n``
sets the count).
"""

import argparse
import atexit
import os
import sys
import threading
import time
from pathlib import Path
from typing import NoReturn


def _policy(args, llm: dict):
    from .search import RulePolicy

    model = args.llm or llm.get("model")
    if not model:
        rules = {k: llm[k] for k in ("pool_size", "n_candidates") if k in llm}
        if getattr(args, "candidates", None):
            rules["n_candidates"] = args.candidates
        return RulePolicy(**rules)
    from .config import _llm_keys
    from .search.llm import LLMPolicy

    cache = Path(args.out or args.resume or ".") / "llm_cache"
    keys = set(_llm_keys()) - {"model"}  # the policy's own arguments, never a hand-kept list
    opts = {k: v for k, v in llm.items() if k in keys}
    if args.api_base:
        opts["api_base"] = args.api_base
    if args.candidates:
        opts["n_candidates"] = args.candidates
    if getattr(args, "no_vision", False):
        opts["vision"] = False
    return LLMPolicy(model, cache_dir=cache, **opts)


def stored_llm(stored: dict) -> dict:
    """The LLM settings a run was made with, from its config: its ``[llm]`` table, its
    model, and the policy's own recorded settings (server, candidates, temperature, ...),
    so that ``--resume`` makes the same requests (and replays them from the cache)."""
    llm = dict(stored.get("config", {}).get("llm", {}))
    if str(stored.get("policy", "")).startswith("llm:"):
        llm["model"] = stored["policy"][4:]
    llm.update({k: v for k, v in stored.get("policy_settings", {}).items() if v is not None})
    return llm


def cmd_design(args) -> int:
    from .config import load_config
    from .progress import PlainProgress, make_progress
    from .search import DesignSettings, design, resume

    if args.resume:
        from .search import RunStore

        stored = RunStore(args.resume).config
        printer = make_progress(stored["settings"]["max_attempts"])
        try:
            result = resume(
                args.resume,
                policy=_policy(args, stored_llm(stored)),
                progress=printer,
                report_follows=not args.no_report,
            )
        finally:
            printer.close()
        printer = PlainProgress()
    else:
        cfg = load_config(args.config)
        out = Path(args.out or f"runs/design-{time.strftime('%Y%m%d-%H%M%S')}")
        d = dict(cfg.design)
        keys = ("start", "population", "generations", "swarms", "max_attempts", "seed", "wall_time")
        for key in (*keys, "workers", "ray_address"):
            if getattr(args, key) is not None:
                d[key] = getattr(args, key)
        if isinstance(d.get("start"), str) and d["start"].endswith(".py"):
            d["start"] = Path(d["start"]).read_text()
        for key in ("max_tokens", "max_cost_usd"):
            if key in cfg.llm:
                d[key] = cfg.llm[key]
        if args.no_report:
            d["baselines"] = ()  # the comparison is for the report only
        settings = DesignSettings(**d)
        batch = None if args.no_batch else cfg.batch
        policy = _policy(args, cfg.llm)
        printer = make_progress(settings.max_attempts)
        printer.say(
            f"design run in {out} (config: {args.config or 'paper case'}; policy: {policy.name})"
        )
        try:
            result = design(
                cfg.plant,
                cfg.scenario,
                run_dir=out,
                policy=policy,
                batch=batch,
                objective=cfg.objective,
                settings=settings,
                progress=printer,
                extra_config={"config": cfg.raw},
                implementation=cfg.implementation,
                report_follows=not args.no_report,
            )
        finally:
            printer.close()
        printer = PlainProgress()
    best = result.best
    if best is None:
        printer.say("no candidate could be tuned")
        return 1
    printer.say(
        "lineage: " + " -> ".join(f"{a.class_name} (J {a.cost:.3f})" for a in result.lineage)
    )
    printer.say(
        f"best: {best.class_name}, J = {best.cost:.4f}, {best.diagnosis.verdict.text()}; "
        f"run folder {result.run_dir}"
    )
    if not args.no_report:
        from .report import build_report

        printer.say(f"report: {build_report(result.run_dir)['html']}")
    return 0


def cmd_report(args) -> int:
    from .report import build_report

    paths = build_report(args.run_dir)
    print(f"wrote {paths['markdown']} and {paths['html']}")
    return 0


def cmd_prompt(args) -> int:
    from .search.context import next_prompts

    for m in next_prompts(args.run_dir):
        print(f"===== {m['role']}")
        print(m["content"])
    return 0


def cmd_simulate(args) -> int:
    """One closed-loop run of a controller file (or template) on a config, with plots."""
    import equinox as eqx
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from .config import load_config
    from .controllers import TEMPLATES, get_template
    from .scenario import nominal_values
    from .search.sandbox import load_controller_class, smoke_test
    from .simulation import simulate

    cfg = load_config(args.config)
    nominal = nominal_values(cfg.plant, cfg.scenario)
    if args.controller in TEMPLATES:
        ctrl = get_template(args.controller).default(nominal)
    else:
        path = Path(args.controller)
        if not path.is_file():
            raise FileNotFoundError(
                f"controller {args.controller!r} is neither a template "
                f"({', '.join(TEMPLATES)}) nor a file"
            )
        source = path.read_text()
        check = smoke_test(source, cfg.plant, cfg.scenario, nominal)
        if not check.ok:
            raise ValueError(f"{path}: rejected by the sandbox: {check.reason}")
        ctrl = load_controller_class(source).default(nominal)
        gains = path.with_name("gains.eqx")
        if gains.exists():
            ctrl = eqx.tree_deserialise_leaves(gains, ctrl)
    res = simulate(cfg.plant, ctrl, cfg.scenario, record=True, implementation=cfg.implementation)
    if cfg.implementation is not None:
        print(f"as implemented: {cfg.implementation.describe()}")
    spec = cfg.objective.spec.check(res.metrics)
    for name, v in res.metrics.summary().items():
        print(f"{name:20s} {v}")
    print("spec: " + ", ".join(f"{k} {'pass' if c['passed'] else 'FAIL'}" for k, c in spec.items()))
    traj = res.trajectory
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    t = np.asarray(traj["time"])
    axes[0].plot(t, np.asarray(traj["output"]), lw=1, label="output")
    axes[0].plot(t, np.asarray(traj["reference"]), "k--", lw=0.8, label="reference")
    axes[1].plot(t, np.asarray(traj["current"]), lw=1)
    axes[2].plot(t, np.asarray(traj["input"]), lw=0.6)
    for ax, label in zip(axes, ("output", "current", cfg.plant.input_name)):
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].set_xlabel("time (s)")
    axes[0].set_title(f"{type(ctrl).__name__} on {type(cfg.plant).__name__}")
    out = Path(args.plot)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    print(f"wrote {out}")
    return 0


def cmd_bench(args) -> int:
    """Run benchmarks/throughput.py from a source checkout."""
    import runpy

    script = Path(__file__).parents[1] / "benchmarks" / "throughput.py"
    if not script.exists():
        raise FileNotFoundError(f"{script} not found: bench runs from a source checkout")
    sys.argv = [str(script), *args.rest]
    runpy.run_path(str(script), run_name="__main__")
    return 0


def cmd_doctor(args) -> int:
    """What this machine gives the design loop: the candidate isolation that runs, JAX."""
    import shutil
    from importlib.metadata import PackageNotFoundError, version

    import jax

    from .search.worker import isolation

    level = isolation()
    print(f"candidate isolation: {level.value}: {level.text}")
    print(f"bubblewrap: {shutil.which('bwrap') or 'not installed (apt-get install bubblewrap)'}")
    print(f"capability checker: RestrictedPython {version('RestrictedPython')}")
    print(f"jax {jax.__version__}: {len(jax.devices())} device(s) {jax.devices()}")
    try:
        ray = version("ray")
        print(f"ray {ray}: --workers ray available (cluster: RAY_ADDRESS or a local instance)")
    except PackageNotFoundError:
        print("ray: not installed (pip install -e '.[cluster]' for --workers ray)")
    return 0


def cmd_linear(args) -> int:
    """Continuous design of a linear controller (``gencontrol_jax.lti``)."""
    import json

    from .lti.config import load_linear
    from .lti.design import design_linear

    plant, members, spec, settings = load_linear(args.config)
    if args.seed is not None:
        import dataclasses

        settings = dataclasses.replace(settings, seed=args.seed)
    print(plant.describe())
    if members:
        print(f"uncertainty batch: {len(members)} plants (every limit must hold on each)")

    def progress(a):
        print(
            f"  {a.structure:12s} worst slack {a.min_slack:+.3f} "
            f"({'meets' if a.met else 'misses'} the spec)  {a.wall_s:.1f} s",
            flush=True,
        )

    design = design_linear(plant, spec, settings, progress=progress, members=members)
    print(design.report())
    print(f"designed in {design.wall_s:.1f} s")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "linear_design.json").write_text(json.dumps(design.as_dict(), indent=1))
        print(f"written: {out / 'linear_design.json'}")
    return 0 if design.met else 1


def cmd_export(args) -> int:
    """The best design of a run folder as C99 (traced in a worker)."""
    from .codegen.run import export_run_c

    code = export_run_c(
        args.run_dir,
        args.c,
        name=args.name,
        precision="double" if args.double else "float",
    )
    out = Path(args.c)
    print(
        f"wrote {out / (code.name + '.h')} and {out / (code.name + '.c')}: {code.class_name}, "
        f"{code.ops_per_step} operations per step, {code.state_size} state values, "
        f"{code.precision}"
    )
    return 0


def cmd_templates(args) -> int:
    from .controllers import TEMPLATES, template_source
    from .search.llm import _first_line

    for name, cls in TEMPLATES.items():
        print(f"{name:20s} {cls.__name__:18s} {_first_line(template_source(name))}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="gencontrol", description="Autonomous controller design.")
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("design", help="run the bi-level design loop (default: the paper case)")
    d.add_argument("config", nargs="?", help="TOML config (default: the paper's boost case)")
    d.add_argument("--llm", metavar="MODEL", help="litellm model string (default: offline rules)")
    d.add_argument("--api-base", help="OpenAI-compatible server URL for --llm")
    d.add_argument(
        "--candidates",
        type=int,
        default=None,
        help="candidates per round (the rule policy's or the model's)",
    )
    d.add_argument(
        "--no-vision",
        action="store_true",
        help="never attach the waveform figure, even for a model that takes images",
    )
    d.add_argument("--out", help="run folder (default runs/design-<time>)")
    d.add_argument("--resume", metavar="DIR", help="continue the run in DIR")
    d.add_argument("--seed", type=int, default=None)
    d.add_argument(
        "--start",
        default=None,
        help="template name or a .py file with a controller (default: the first rung of "
        "the plant's family: smc on a boost, pi_voltage on other converters, pi on linear "
        "plants and drives)",
    )
    d.add_argument("--population", type=int, default=None)
    d.add_argument("--generations", type=int, default=None)
    d.add_argument(
        "--swarms",
        type=int,
        default=None,
        help="independent PSO swarms per candidate, run side by side in the same programs "
        "(restarts: the best swarm's gains are kept; default 1)",
    )
    d.add_argument("--max-attempts", type=int, default=None)
    d.add_argument("--wall-time", type=float, default=None, help="seconds")
    d.add_argument("--no-batch", action="store_true", help="tune on the nominal case only")
    d.add_argument(
        "--workers",
        choices=["local", "ray"],
        default=None,
        help="where candidate workers run: local processes (default) or Ray tasks "
        "(pip install -e '.[cluster]'; a round's candidates in parallel)",
    )
    d.add_argument(
        "--ray-address",
        default=None,
        help="Ray cluster address (default: RAY_ADDRESS, else a local Ray instance)",
    )
    d.add_argument(
        "--no-report",
        action="store_true",
        help="skip the report at the end (and the baseline templates tuned for its comparison)",
    )
    d.set_defaults(func=cmd_design)
    r = sub.add_parser("report", help="(re)build the Markdown + HTML report of a run folder")
    r.add_argument("run_dir")
    r.set_defaults(func=cmd_report)
    pr = sub.add_parser(
        "prompt", help="print the prompts a language model would get next in a run folder"
    )
    pr.add_argument("run_dir")
    pr.set_defaults(func=cmd_prompt)
    m = sub.add_parser("simulate", help="one closed-loop run of a controller, with plots")
    m.add_argument("config", nargs="?", help="TOML config (default: the paper case)")
    m.add_argument(
        "--controller",
        required=True,
        help="template name, or a controller .py file (gains.eqx beside it is loaded)",
    )
    m.add_argument("--plot", default="simulation.png", help="output PNG")
    m.set_defaults(func=cmd_simulate)
    b = sub.add_parser("bench", help="throughput benchmark (benchmarks/throughput.py)")
    b.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for throughput.py")
    b.set_defaults(func=cmd_bench)
    lin = sub.add_parser(
        "linear",
        help="continuous design of a linear controller for a transfer-function plant "
        "(margins and step response judged exactly; C(s) and C(z) printed)",
    )
    lin.add_argument("config", help="TOML with [plant] type = 'tf', [spec], [linear]")
    lin.add_argument("--out", help="folder for linear_design.json")
    lin.add_argument("--seed", type=int, default=None)
    lin.set_defaults(func=cmd_linear)
    e = sub.add_parser(
        "export", help="the best controller of a run folder as dependency-free C99 (.h/.c)"
    )
    e.add_argument("run_dir")
    e.add_argument("--c", required=True, metavar="DIR", help="folder for NAME.h and NAME.c")
    e.add_argument("--name", default="controller", help="file, type and function prefix")
    e.add_argument("--double", action="store_true", help="double arithmetic (default float)")
    e.set_defaults(func=cmd_export)
    t = sub.add_parser("templates", help="list the controller template library")
    t.set_defaults(func=cmd_templates)
    dr = sub.add_parser("doctor", help="which candidate isolation runs here, JAX devices")
    dr.set_defaults(func=cmd_doctor)
    args = ap.parse_args(argv)
    try:
        from ._devices import use_host_devices

        use_host_devices()  # every core a JAX device (GENCONTROL_HOST_DEVICES=n to choose)
        if args.func is cmd_design:
            from .search.worker import prestart

            # the run's first candidate worker starts now (it imports JAX while this
            # process imports the library and builds the run's problems); a run on Ray
            # closes it unused
            prestart()
        return args.func(args)
    except (ValueError, FileNotFoundError, FileExistsError, ImportError, RuntimeError) as e:
        print(f"gencontrol: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            "gencontrol: interrupted; the run folder is consistent, continue it with --resume",
            file=sys.stderr,
        )
        return 130


def run(argv=None) -> NoReturn:
    """The ``gencontrol`` command: :func:`main`, then the process ends without Python's
    interpreter teardown, which with JAX loaded takes about 0.6 s after everything is
    written. What that teardown does for a program is done first, in its order: the
    threading module's shutdown (idle thread-pool workers told to stop, other
    non-daemon threads waited for), the exit handlers (the prestarted worker is closed,
    logging is flushed), the standard streams flushed. An exception (argparse's exit
    included) leaves as usual."""
    code = main(argv)
    # the interpreter's own first step at exit (CPython; skipped where it is missing)
    getattr(threading, "_shutdown", lambda: None)()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):  # closed, a broken pipe, or none
            pass
    os._exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    run()
