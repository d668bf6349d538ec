"""The tasks a worker process runs (never imported by the design process's hot path).

Each takes a task dict from the design process and the worker's setup (the run's
problems and nominal values) and returns plain JSON-able data. Candidate source is
loaded only here, through the capability loader (:mod:`.restricted`).
"""

import base64
import io

import numpy as np

from .attempt import (
    AttemptJob,
    controller_bytes,
    controller_from,
    rebuilt,
    run_attempt,
    smoke,
)
from .errors import describe_error
from .restricted import SandboxError, check_source, load_controller_class
from .worker import WAVEFORM_KEYS


def _npy(array) -> str:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return base64.b64encode(buf.getvalue()).decode()


def _controller(spec: dict, nominal: dict):
    """A controller from ``{"template": name}`` or ``{"source", "unit_point"}``, each
    with its tuned ``"gains"`` where the spec has them (:func:`.attempt.rebuilt`)."""
    if "template" in spec:
        from ..controllers import get_template

        template = get_template(spec["template"]).default(nominal)
        if "unit_point" not in spec and not spec.get("gains"):
            return template
        return rebuilt(template, spec.get("unit_point", ()), spec.get("gains"))
    return controller_from(spec["source"], nominal, spec["unit_point"], spec.get("gains"))


def task_attempt(task, setup, emit):
    return run_attempt(AttemptJob(**task["job"]), setup["problems"], setup["nominal"], emit)


def task_smoke(task, setup, emit):
    """The candidate check alone: static, load, construct, first step, short runs."""
    static = check_source(task["source"])
    if not static.ok:
        return {"ok": False, "stage": static.stage, "reason": static.reason, "class_name": ""}
    from .attempt import CandidateFailure

    plant, scenario = setup["problems"]["nominal"].member(0)
    try:
        try:
            cls = load_controller_class(task["source"])
        except SandboxError as e:
            raise CandidateFailure("load", str(e)) from None
        except (Exception, RecursionError) as e:
            raise CandidateFailure("load", f"load failed{describe_error(e)}") from None
        info = smoke(
            cls,
            setup["nominal"],
            plant,
            scenario,
            periods=task.get("periods", 400),
            n_gain_sets=task.get("n_gain_sets", 4),
        )
    except CandidateFailure as f:
        return {"ok": False, "stage": "smoke", "reason": f.reason, "class_name": static.class_name}
    return {
        "ok": True,
        "stage": "smoke",
        "reason": "",
        "class_name": static.class_name,
        "info": {"class": cls.__name__, "gains": info["gains"], "finite_gain_sets": info["finite"]},
    }


def task_verify(task, setup, emit):
    from .attempt import verification_checks

    ctrl = _controller(task["controller"], setup["nominal"])
    job = AttemptJob(**task["job"])
    checks = verification_checks(job, setup["problems"], ctrl, None, emit)
    return {"ok": True, "checks": [c.to_dict() for c in checks]}


def task_leaves(task, setup, emit):
    ctrl = _controller(task["controller"], setup["nominal"])
    return {"ok": True, "leaves": controller_bytes(ctrl)}


def task_baseline(task, setup, emit):
    """Tune a library template with the run's budget (the report's comparison)."""
    from ..controllers import get_template
    from ..tuning import evaluate_nominal_and_batch, tune
    from ..tuning.pso import folded_key

    problems, nominal = setup["problems"], setup["nominal"]
    tune_problem = problems["batch"] or problems["nominal"]
    template = get_template(task["template"]).default(nominal)
    res = tune(
        tune_problem,
        template,
        key=folded_key(task["seed"], task["offset"]),
        population=task["population"],
        generations=task["generations"],
        swarms=task["swarms"],
    )
    # as the design loop scores its candidates (the nominal case as the batch's member 0)
    ev_nom, ev_b = evaluate_nominal_and_batch(
        problems["nominal"], problems["batch"], res.controller, scored=res.evaluation
    )
    return {
        "ok": True,
        "template": task["template"],
        "cost": res.cost,
        "gains": res.gains,
        "passed": bool(ev_nom.passed and (ev_b.passed if ev_b else True)),
        "nominal": ev_nom.summary(),
        "batch": ev_b.summary() if ev_b else None,
    }


def task_report(task, setup, emit):
    """Recorded runs and the linear analysis of the report's controllers. The recorded
    runs go out first, as a ``report_waveforms`` event (the report draws them while the
    linear analysis runs here); the result holds the rest. A ``report_started`` event
    goes out first: the report draws its convergence plot while the runs simulate.

    Each controller's recorded runs, the final one's linear analysis and its loops
    (with implementation effects) are independent programs: they run two at a time in
    threads of their own (on a first run their compile is most of the task, and XLA
    compiles outside the interpreter's lock), the waveforms sent once the recorded runs
    are in; the first failure ends the task (what has not started is not run)."""
    from concurrent.futures import ThreadPoolExecutor

    from .._threads import with_this_threads_jax_settings as in_this_thread
    from ..tuning import evaluate, evaluate_nominal_and_batch

    emit("report_started")
    problems, nominal = setup["problems"], setup["nominal"]
    out = {"ok": True, "waveforms": {}, "envelope": None, "linear": None}
    implemented = problems["nominal"].implementation is not None
    if implemented:  # the ideal loop beside the implemented one
        out["ideal_waveforms"] = {}
    keys = ("time", "output", "current", "input", "reference")
    labels = [label for label, _ in task["controllers"]]
    ctrls = [_controller(spec, nominal) for _, spec in task["controllers"]]
    final = ctrls[-1] if ctrls else None

    def recorded(ctrl, last: bool) -> dict:
        """One controller's nominal run (the final one's batch too: the envelope) and,
        with implementation effects, its ideal loop's."""
        runs = {"envelope": None, "ideal": None}
        if not last:
            runs["nominal"] = evaluate(problems["nominal"], ctrl, record=True).trajectory
        else:  # the final one: its batch run gives the envelope (and its nominal run)
            ev_nom, ev_batch = evaluate_nominal_and_batch(
                problems["nominal"], problems["batch"], ctrl, record=True
            )
            runs["nominal"] = ev_nom.trajectory
            if ev_batch is not None:
                t_b = ev_batch.trajectory
                runs["envelope"] = {"time": _npy(t_b["time"][0]), "output": _npy(t_b["output"])}
        if implemented:
            runs["ideal"] = evaluate(problems["nominal"].ideal, ctrl, record=True).trajectory
        return runs

    # two at a time (the worker's memory limit holds for all of them together), in the
    # order they are needed: the recorded runs, then the linear analysis and the loops
    pool = ThreadPoolExecutor(2, thread_name_prefix="report")
    try:
        runs = [
            pool.submit(in_this_thread(recorded), c, i == len(ctrls) - 1)
            for i, c in enumerate(ctrls)
        ]
        later = {}
        if final is not None:
            later["linear"] = pool.submit(in_this_thread(_linear), problems["nominal"], final)
            if implemented:
                later["loops"] = pool.submit(in_this_thread(_loops), problems, final)
        for label, future in zip(labels, runs):
            r = future.result()
            out["waveforms"][label] = {k: _npy(r["nominal"][k][0]) for k in keys}
            if r["envelope"] is not None:
                out["envelope"] = r["envelope"]
            if implemented:
                out["ideal_waveforms"][label] = {k: _npy(r["ideal"][k][0]) for k in keys}
        emit("report_waveforms", **{k: out.pop(k) for k in WAVEFORM_KEYS if k in out})
        for name, future in later.items():
            out[name] = future.result()
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)  # (the failure: nothing more starts)
        raise
    pool.shutdown(wait=True)
    if final is not None:
        out["transfer_functions"] = _transfer_functions(problems["nominal"], final)
    return out


def task_waveforms(task, setup, emit):
    """One controller's recorded nominal run (the figure a vision model is shown)."""
    from ..tuning import evaluate

    ctrl = _controller(task["controller"], setup["nominal"])
    traj = evaluate(setup["problems"]["nominal"], ctrl, record=True).trajectory
    keys = ("time", "output", "current", "input", "reference")
    return {"ok": True, "waveforms": {k: _npy(traj[k][0]) for k in keys}}


def task_verify_draws(task, setup, emit):
    """The best design on many plant draws (montecarlo.verify_draws), as numbers."""
    from ..montecarlo import verify_draws

    ctrl = _controller(task["controller"], setup["nominal"])
    res = verify_draws(
        setup["problems"]["nominal"],
        ctrl,
        task["ranges"],
        draws=task["draws"],
        seed=task["seed"],
        mode=task["mode"],
        chunk=task["chunk"],
    )
    return {"ok": True, "result": res.to_dict()}


def _loops(problems, controller) -> list[dict]:
    """The final controller on the implemented loop and on the ideal one: J, verdict and
    worst-case spec figures of the nominal case and the batch."""
    from ..tuning import evaluate

    rows = []
    for loop, ideal in (("as implemented", False), ("ideal loop", True)):
        row = {"loop": loop}
        for name in ("nominal", "batch"):
            problem = problems[name]
            if problem is None:
                row[name] = None
                continue
            ev = evaluate(problem.ideal if ideal else problem, controller)
            row[name] = {"J": ev.cost, "passed": bool(ev.passed), "summary": ev.summary()}
        rows.append(row)
    return rows


def _transfer_functions(problem, controller) -> dict | None:
    """C(s), F(s) and the Tustin C(z), F(z) at the run's control period, as numbers, for
    a continuous linear controller (None for any other law)."""
    from ..controllers.base import AbstractContinuous

    if not isinstance(controller, AbstractContinuous):
        return None
    _, scenario = problem.member(0)
    try:
        return controller.transfer_functions(scenario.control_period).as_dict()
    except Exception as e:
        return {"error": f"transfer functions unavailable{describe_error(e)}"}


def task_export_c(task, setup, emit):
    """The C99 export of a controller (traced here: its source may be untrusted)."""
    import ast

    from ..codegen import UnsupportedPrimitive, generate_c, measurement_names

    spec = task["controller"]
    ctrl = _controller(spec, setup["nominal"])
    plant, scenario = setup["problems"]["nominal"].member(0)
    doc = ""
    if "source" in spec:
        doc = (ast.get_docstring(ast.parse(spec["source"])) or "").strip().split("\n")[0]
    try:
        code = generate_c(
            ctrl,
            setup["nominal"],
            name=task["name"],
            precision=task["precision"],
            measurements=measurement_names(plant, scenario),
            description=doc,
        )
    except UnsupportedPrimitive as e:
        return {"ok": False, "stage": "export", "reason": str(e)}
    return {"ok": True, "code": code.to_dict()}


def _linear(problem, controller) -> dict:
    from ..analysis import analyse

    plant, scenario = problem.member(0)
    try:
        a = analyse(plant, controller, scenario, integrator=problem.integrator, delay=problem.delay)
    except Exception as e:  # a structure the linearisation cannot handle
        return {"error": f"linear analysis unavailable{describe_error(e)}"}
    return {
        "dt": a.dt,
        "poles_z": [[float(p.real), float(p.imag)] for p in a.poles_z],
        "stable": a.stable,
        "phase_margin": a.phase_margin,
        "gain_margin_db": a.gain_margin_db,
        "gain_crossover": a.gain_crossover,
        "phase_crossover": a.phase_crossover,
        "sensitivity_peak": a.sensitivity_peak,
        "bandwidth": a.bandwidth,
        "frequencies": _npy(a.frequencies),
        "loop_gain": _npy(np.stack([a.loop_gain.real, a.loop_gain.imag])),
        "closed_loop": _npy(np.stack([a.closed_loop.real, a.closed_loop.imag])),
        "measurement_names": list(a.measurement_names),
        "set_aside": list(a.set_aside),
        "max_pole_real": a.max_pole_real,
    }


TASKS = {
    "attempt": task_attempt,
    "smoke": task_smoke,
    "verify": task_verify,
    "leaves": task_leaves,
    "baseline": task_baseline,
    "report": task_report,
    "waveforms": task_waveforms,
    "verify_draws": task_verify_draws,
    "export_c": task_export_c,
}


def run(task: dict, setup: dict, emit) -> dict:
    try:
        fn = TASKS[task["task"]]
    except KeyError:
        return {"ok": False, "stage": "worker", "reason": f"unknown task {task.get('task')!r}"}
    return fn(task, setup, emit)
