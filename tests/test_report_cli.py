"""Report from a run folder, and the command line's behaviour for users."""

import base64
import re
import subprocess
import sys

import pytest

import gencontrol_jax as gc
from gencontrol_jax.cli import main
from gencontrol_jax.report import build_report
from gencontrol_jax.search import DesignSettings, design, worker

#: the worker the small run left for its report (``design(report_follows=True)``)
LEFT_FOR_REPORT: list = []


#: where and when the comparison templates began: (thread, design rounds done by then,
#: whether their clock ran), and that clock
TEMPLATES_BEGAN: list = []
CLOCKS: list = []
#: the design rounds done when the run asked for the report's worker, at each ask
PRESTARTS: list = []


@pytest.fixture(scope="module")
def small_run(tmp_path_factory, paper):
    import threading

    from gencontrol_jax.search import loop, verification

    plant, scenario, _ = paper
    run_dir = tmp_path_factory.mktemp("report") / "run"
    tune = verification.tune_baselines
    prestart = loop.prestart

    def asked(*args, **kwargs):
        log = run_dir / "events.jsonl"  # (none yet: the run's first worker)
        PRESTARTS.append(log.read_text().count('"type": "round_done"') if log.exists() else None)
        return prestart(*args, **kwargs)

    def templates(*args, **kwargs):
        rounds = (run_dir / "events.jsonl").read_text().count('"type": "round_done"')
        clock = args[6]  # (the wall-time limits and priority: the rounds' end)
        TEMPLATES_BEGAN.append((threading.current_thread().name, rounds, clock.is_set()))
        CLOCKS.append(clock)
        return tune(*args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(verification, "tune_baselines", templates)
        mp.setattr(loop, "prestart", asked)
        design(
            plant,
            scenario,
            run_dir=run_dir,
            batch=gc.uncertainty_batch(plant, scenario, {"inductance": 0.3}),
            settings=DesignSettings(population=8, generations=3, max_attempts=2, verify=True),
            report_follows=True,
        )
    LEFT_FOR_REPORT[:] = list(worker._PRESTARTED)
    yield run_dir
    worker.discard_prestarted()  # (when the first test did not take it)


def test_report_is_self_contained(small_run, monkeypatch):
    """The report, from its run folder; its worker is the one the run started as its
    last round began (``report_follows``: it imports JAX beside that round's candidate,
    not after the run): no worker starts here. The comparison templates
    were tuned beside the rounds, in a thread of their own that began before any round
    ended. The convergence plot is drawn while the worker simulates (after the task
    went out), the waveform figures while it still runs the linear analysis."""
    from gencontrol_jax.report import build

    assert TEMPLATES_BEGAN == [("gencontrol-baselines", 0, False)]
    # (the run's first worker, before its folder exists;) the report's asked for as the
    # second (last: two attempts) round began, and again after the rounds (that one
    # running still: kept)
    assert PRESTARTS == [None, 1, 2]
    assert CLOCKS[0].is_set()  # set as the rounds ended
    (left,) = LEFT_FOR_REPORT
    assert left.proc.poll() is None
    started, order = [], []
    start, request, waveforms = worker.Worker.__init__, worker.Worker.request, build._waveforms
    convergence = build._convergence
    monkeypatch.setattr(
        worker.Worker, "__init__", lambda w, *a, **kw: started.append(w) or start(w, *a, **kw)
    )
    monkeypatch.setattr(
        worker.Worker,
        "request",
        lambda *a, **kw: (order.append("task"), request(*a, **kw), order.append("result"))[1],
    )
    monkeypatch.setattr(
        build, "_waveforms", lambda *a, **kw: (order.append("waveforms"), waveforms(*a, **kw))[1]
    )
    monkeypatch.setattr(
        build,
        "_convergence",
        lambda *a, **kw: (order.append("convergence"), convergence(*a, **kw))[1],
    )
    paths = build_report(small_run)
    assert not started and not worker._PRESTARTED
    assert left.proc.poll() is not None  # adopted, used and closed by the report
    assert order == ["task", "convergence", "waveforms", "result"]
    md = paths["markdown"].read_text()
    for section in (
        "## Convergence",
        "## Waveforms",
        "## Uncertainty batch",
        "## Spec compliance",
        "## Lineage",
        "## Final controller",
        "## Linear analysis of the final loop",
    ):
        assert section in md
    assert "| phase margin |" in md and "| gain margin |" in md
    page = paths["html"].read_text()
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(images) == 4  # convergence, waveforms, envelope, Bode + Nyquist
    assert all(base64.b64decode(i)[:8] == b"\x89PNG\r\n\x1a\n" for i in images)
    assert "<script" not in page and "http" not in page.split("<body>")[1][:2000]


def test_cli_report_and_templates(small_run, capsys):
    assert main(["report", str(small_run)]) == 0
    assert "report.html" in capsys.readouterr().out
    assert main(["templates"]) == 0
    out = capsys.readouterr().out
    assert "adaptive_smc" in out and "AdaptiveSMC" in out


def test_cli_prompt_shows_what_a_model_would_get_next(small_run, capsys):
    """`gencontrol prompt RUN`: the next system and user prompts of a run, offline, with
    the batch's ranges and the current best's diagnosis."""
    assert main(["prompt", str(small_run)]) == 0
    out = capsys.readouterr().out
    system, user = out.split("===== user")
    assert "===== system" in system and "Model equations:" in system
    assert "Uncertainty batch: 3 members" in system and "inductance 0.0007 .. 0.0013" in system
    assert "The current best controller" in user and "Waveform features:" in user


def test_cli_bad_input_is_one_line(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "gencontrol_jax.cli", "report", str(tmp_path / "missing")],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "gencontrol: error:" in res.stderr
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "gencontrol_jax.cli",
            "design",
            "--start",
            "pid2",
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode != 0
    assert "pid2" in res.stderr and "Traceback" not in res.stderr


def test_cli_simulate_best_controller_of_a_run(small_run, tmp_path, capsys):
    png = tmp_path / "sim.png"
    assert (
        main(
            [
                "simulate",
                "--controller",
                str(small_run / "best" / "controller.py"),
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "overshoot" in out and "spec:" in out
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["simulate", "--controller", "nope", "--plot", str(png)]) == 2


def test_live_progress_renders_in_a_terminal_and_plain_lines_otherwise(small_run, capsys):
    import io
    import json

    from rich.console import Console

    from gencontrol_jax.progress import LiveProgress, PlainProgress, make_progress

    events = [json.loads(x) for x in (small_run / "events.jsonl").read_text().splitlines()]
    events.insert(3, {"type": "generation", "id": 0, "generation": 2, "best": 1.5, "of": 3})
    buf = io.StringIO()
    live = LiveProgress(2, console=Console(file=buf, force_terminal=True, width=120))
    for e in events:
        live(e)
    live.close()
    screen = buf.getvalue()
    assert "design" in screen and "best J" in screen and "finished" in screen
    plain = make_progress(2, live=False)
    assert isinstance(plain, PlainProgress)
    for e in events:
        plain(e)
    out = capsys.readouterr().out.splitlines()
    assert any("tuned: J =" in line for line in out)
    assert all("\x1b[" not in line for line in out)  # no terminal control codes


def test_report_html_shows_the_plots_in_a_headless_browser(small_run, tmp_path):
    import os
    import shutil

    import matplotlib.image as mpimg

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        if os.environ.get("CI"):
            pytest.fail("CI must provide chromium (.ci/run installs it)")
        pytest.skip("chromium is not installed here")
    html = build_report(small_run)["html"]
    shot = tmp_path / "shot.png"
    subprocess.run(
        [
            browser,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--screenshot={shot}",
            "--window-size=1100,1800",
            html.as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    img = mpimg.imread(shot)[..., :3]
    # the embedded matplotlib figures are there: plenty of C0-blue plot pixels
    blue = (img[..., 2] > img[..., 0] + 0.25) & (img[..., 2] > 0.5)
    assert blue.mean() > 0.002, f"only {blue.mean():.4%} blue pixels: plots not rendered"


def test_the_report_takes_the_final_nominal_run_from_its_batch_run(monkeypatch):
    """The report's worker records the final controller once, on the batch: its nominal
    waveforms are the batch's member 0 (the nominal case, as the design loop scores
    it), not a second recorded simulation of the nominal problem. Each controller's
    recorded runs and the final one's linear analysis run in threads of their own (on a
    first run their compiles overlap); the waveforms go out as one event, before the
    result."""
    import io
    import threading

    import numpy as np

    import gencontrol_jax.tuning as tuning
    from gencontrol_jax.search import tasks

    case = gc.paper_case(t_end=0.03)
    nominal_problem = gc.Problem.build(*case)
    batch_problem = gc.Problem.build(
        *gc.uncertainty_batch(case.plant, case.scenario, {"inductance": 0.3}), case.objective
    )
    assert batch_problem.leads(nominal_problem)
    calls, threads = [], []
    real = tuning.evaluate

    def counted(problem, controller, **kwargs):
        calls.append((problem.batch_size, kwargs.get("record", False)))
        threads.append(threading.current_thread().name)
        return real(problem, controller, **kwargs)

    monkeypatch.setattr(tuning, "evaluate", counted)
    monkeypatch.setattr(tuning.problem, "evaluate", counted)  # evaluate_nominal_and_batch's
    setup = {
        "problems": {"nominal": nominal_problem, "batch": batch_problem},
        "nominal": case.nominal_values(),
    }
    task = {
        "controllers": [
            ("initial", {"template": "smc"}),
            ("final", {"template": "smc_boundary_layer"}),
        ]
    }
    sent = []
    linear = tasks._linear

    def analysed(*args):
        threads.append(threading.current_thread().name)
        return linear(*args)

    monkeypatch.setattr(tasks, "_linear", analysed)
    rest = tasks.task_report(task, setup, lambda type_, **data: sent.append((type_, data)))
    # the task's start goes out at once (the report draws meanwhile), then the recorded
    # runs, as one event
    (started, _), (kind, out) = sent
    assert started == "report_started"
    assert kind == "report_waveforms" and "linear" in rest and "waveforms" not in rest
    recorded = [c for c in calls if c[1]]
    assert sorted(recorded) == [(1, True), (batch_problem.batch_size, True)]
    # the two recorded runs and the linear analysis, each in a thread of the task's
    assert len(threads) == 3 and all(t.startswith("report") for t in threads), threads

    def arr(b64):
        return np.load(io.BytesIO(base64.b64decode(b64)), allow_pickle=False)

    final = arr(out["waveforms"]["final"]["output"])
    np.testing.assert_array_equal(final, arr(out["envelope"]["output"])[0])
    alone = real(
        nominal_problem,
        tasks._controller({"template": "smc_boundary_layer"}, setup["nominal"]),
        record=True,
    )
    np.testing.assert_allclose(final, np.asarray(alone.trajectory["output"][0]), rtol=1e-5)


def test_report_figures_hold_their_labels_at_fixed_margins(monkeypatch):
    """The figures are saved at fixed margins (no layout pass from their contents): the
    left margin is sized from the widest y tick label, so a small output (-0.00125, as
    a transfer-function plant's) or a large one keeps its tick and axis labels inside
    the image; the convergence plot's J ticks are plain numbers below 1 too."""
    import io

    import numpy as np

    from gencontrol_jax.report import build

    drawn, ticks = [], []
    png = build._png

    def measured(fig):
        box = fig.get_tightbbox(fig.canvas.get_renderer())  # inches, figure origin
        w, h = fig.get_size_inches()
        drawn.append((box.x0, box.y0, box.x1 - w, box.y1 - h))
        ax = fig.axes[0]
        ticks.append([t.get_text() for m in (False, True) for t in ax.get_yticklabels(minor=m)])
        return png(fig)

    monkeypatch.setattr(build, "_png", measured)

    def enc(a):
        buf = io.BytesIO()
        np.save(buf, np.asarray(a))
        return base64.b64encode(buf.getvalue()).decode()

    t = np.linspace(0.0, 0.75, 2000)
    small = -0.00125 + 0.0005 * np.exp(-20 * t)
    run = {
        "time": enc(t),
        "output": enc(small),
        "current": enc(4 + np.sin(300 * t)),
        "input": enc(12345.6 + 1000 * np.sin(50 * t)),
        "reference": enc(np.full_like(t, -0.00125)),
    }
    plant = gc.paper_case().plant
    build._waveforms(plant, {"initial: A": run, "final: B": run})
    build._waveforms(plant, {"initial: A": run, "final: B": run}, {"initial: A": run}, "ADC")
    build._envelope(plant, {"time": enc(t), "output": enc(np.stack([small] * 3))}, small)

    class Tried:
        def __init__(self, i, cost, name):
            self.id, self.cost, self.class_name, self.ok = i, cost, name, True

    names = ["PIController", "LeadLag", "PIDFiltered", "PIDWithFeedforwardAndAntiWindup"]
    costs = [0.36, 0.33, 0.315, 0.31]
    build._convergence([Tried(i, c, n) for i, (c, n) in enumerate(zip(costs, names))])
    for x0, y0, over_w, over_h in drawn:
        assert x0 >= 0 and y0 >= 0 and over_w <= 0 and over_h <= 0, drawn
    j_ticks = [t for t in ticks[-1] if t]
    assert "0.3" in j_ticks and not any("e" in t or "$" in t for t in j_ticks), j_ticks
