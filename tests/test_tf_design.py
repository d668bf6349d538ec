"""The design loop, config and CLI on transfer-function plants; the tf_zoo benchmark."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.analysis import analyse
from gencontrol_jax.config import ConfigError, build_config, load_config
from gencontrol_jax.search import DesignSettings, design
from gencontrol_jax.tracking import CATEGORIES, generate_cases

ROOT = Path(__file__).resolve().parents[1]
TF_CONFIG = ROOT / "gencontrol_jax" / "configs" / "tf_second_order_delay.toml"


def test_tf_config_builds_a_tracking_problem():
    cfg = load_config(TF_CONFIG)
    assert isinstance(cfg.plant, gc.TransferFunctionPlant)
    assert cfg.plant.delay == pytest.approx(0.2)
    dt = cfg.scenario.control_period
    assert abs(0.2 / dt - round(0.2 / dt)) < 1e-9  # the delay is whole periods
    assert cfg.scenario.t_end == pytest.approx(12.0, rel=1e-3)  # 3 x settling-time limit
    assert cfg.objective.spec.value("phase_margin") == 45.0 and cfg.objective.spec.needs_linear
    assert cfg.batch[0].gain.shape == (3,)  # nominal + two gain corners
    assert cfg.design["start"] == "pi"


@pytest.mark.parametrize(
    ("plant", "message"),
    [
        ({"type": "tf", "den": [1.0, 1.0]}, "plant.num is required"),
        ({"type": "tf", "num": [1.0, 2.0, 3.0], "den": [1.0, 1.0]}, "improper"),
        ({"type": "tf", "num": [1.0], "den": "s+1"}, "plant.den must be a list of numbers"),
        ({"type": "tf", "num": [1.0], "den": [1.0, 1.0], "delay": -1.0}, "delay must be >= 0"),
        ({"type": "tf", "num": [1.0], "den": [1.0, 1.0], "zeros": [1]}, "unknown key plant.zeros"),
        ({"type": "tf", "num": [1.0, 0.0], "den": [1.0, 1.0]}, "DC gain 0"),
    ],
)
def test_bad_tf_configs_name_the_problem(plant, message):
    with pytest.raises(ConfigError, match=message):
        build_config({"plant": plant})


def test_frequency_spec_keys_are_validated():
    base = {"plant": {"type": "tf", "num": [1.0], "den": [1.0, 1.0]}}
    with pytest.raises(ConfigError, match=r"spec.phase_margin must be > 0 \(in deg\)"):
        build_config({**base, "spec": {"phase_margin": -10.0}})
    cfg = build_config({**base, "spec": {"max_pole_real": -0.01}})
    assert cfg.objective.spec.value("max_pole_real") == pytest.approx(-0.01)


def test_design_refuses_a_start_template_for_another_plant(tmp_path):
    """A start template of another family is refused naming both; without one the
    design starts at the plant family's first rung (a PI for a linear plant)."""
    from gencontrol_jax.search.policies import default_start

    plant = gc.TransferFunctionPlant(num=[1.0], den=[1.0, 1.0])
    with pytest.raises(
        ValueError,
        match="start template 'smc' is written for AbstractBoost plants; for "
        "TransferFunctionPlant start from one of pi, pid, lead_lag, pid_2dof",
    ):
        design(
            plant,
            gc.step_scenario(plant),
            run_dir=tmp_path / "r",
            settings=DesignSettings(start="smc"),
        )
    assert default_start(plant) == "pi" and default_start(gc.BoostAveraged) == "smc"
    assert default_start(gc.BuckSwitched) == "pi_voltage"


@pytest.mark.slow
def test_cli_solves_the_shipped_tf_config(tmp_path):
    """The shipped example: `gencontrol design` meets every limit, margins included."""
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "gencontrol_jax.cli", "design", str(TF_CONFIG), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "spec met" in proc.stdout
    summary = json.loads((out / "best" / "summary.json").read_text())
    assert summary["diagnosis"]["passed"]
    specs = summary["diagnosis"]["specs"]
    assert specs["phase_margin"]["worst"] > 45.0 and specs["gain_margin"]["worst"] > 6.0
    report = (out / "report" / "report.md").read_text()
    assert "## Linear analysis of the final loop" in report and "loop.png" in report
    assert (out / "report" / "loop.png").stat().st_size > 10_000
    # the margins the run reports are those of an independent analysis of the saved loop
    cfg = load_config(TF_CONFIG)
    ctrl = gc.search.load_best(out)
    a = analyse(cfg.plant, ctrl, cfg.scenario)
    assert a.phase_margin == pytest.approx(specs["phase_margin"]["nominal"], abs=1.0)
    # the report prints the final controller's C(s) and C(z) (computed in the worker)
    assert "## Controller transfer functions" in report
    tfs = ctrl.transfer_functions(cfg.scenario.control_period)
    assert tfs.text() in report


def test_generated_cases_cover_every_category_and_kind():
    cases = generate_cases(6, seed=3)
    assert [c.category for c in cases].count("higher_order") == 6
    kinds = {(c.category, c.kind) for c in cases}
    assert len(kinds) == 9
    for c in cases:
        assert 30 <= c.spec.value("phase_margin") <= 60 and c.spec.value("settling_time") > 0
        unstable = np.any(c.plant.poles().real > 0)
        assert unstable == (c.kind == "unstable")
        assert (c.plant.delay > 0) == (c.kind == "delay") or c.category == "first_order"
        if c.category == "higher_order":
            assert 3 <= c.plant.order <= 6
    # seeded: the same draw twice
    again = generate_cases(6, seed=3)
    assert [c.plant.den for c in again] == [c.plant.den for c in cases]


@pytest.mark.slow
def test_tf_zoo_benchmark_runs_and_reports_per_category(tmp_path):
    """The design loop mode of the benchmark (the older generated cases)."""
    out = tmp_path / "zoo.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "tf_zoo.py"),
            "--design-loop",
            "--per-category",
            "1",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads(out.read_text())
    assert set(data["summary"]) == set(CATEGORIES)
    assert all(data["summary"][c]["n"] == 1 for c in CATEGORIES)
    assert data["overall_rate"] >= 2 / 3, [
        (r["category"], r["passed"], r["values"]) for r in data["cases"]
    ]
    for line in ("first_order", "second_order", "higher_order", "all"):
        assert line in proc.stdout
    assert all(r["evaluations"] > 0 and r["wall_s"] > 0 for r in data["cases"])


def test_tf_zoo_suite_grades_the_continuous_designer_and_the_grid(tmp_path):
    """The linear suite: tasks drawn, designed, graded by python-control, beside the grid."""
    out = tmp_path / "suite.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "tf_zoo.py"),
            "--per-class",
            "1",
            "--classes",
            "fo_unstable",
            "so_moderate",
            "--population",
            "24",
            "--generations",
            "16",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    data = json.loads(out.read_text())
    assert set(data["summary"]) == {"fo_unstable", "so_moderate"}
    rows = data["tasks"]
    assert len(rows) == 2 and all(r["passed"] for r in rows), rows
    # the library's verdict is python-control's grade
    assert all(r["passed"] == r["library_says_met"] for r in rows)
    assert "grid search" in proc.stdout and data["design_s_per_task"] > 0


def test_rule_policy_climbs_the_linear_ladder(tmp_path):
    """A lightly damped plant with a tight settling limit: PI cannot, PID can."""
    plant = gc.TransferFunctionPlant(num=[1.0], den=[1.0, 0.4, 1.0])
    spec = gc.Spec(overshoot=0.2, phase_margin=50.0, settling_time=6.0)
    _, scenario, objective = gc.tracking_case(plant, spec, t_end=30.0)
    res = design(
        plant,
        scenario,
        run_dir=tmp_path / "run",
        objective=objective,
        settings=DesignSettings(
            start="pi", population=24, generations=12, extra_rounds=0, verify=False, baselines=()
        ),
    )
    names = [a.class_name for a in res.history.attempts]
    assert names[0] == "PI" and not res.history.attempts[0].diagnosis.passed
    assert res.best.diagnosis.passed and res.best.class_name in ("PID", "LeadLag", "PID2DOF")
    assert res.lineage[0].class_name == "PI"
    assert "phase" in res.best.candidate.rationale or "lead" in res.best.candidate.rationale
