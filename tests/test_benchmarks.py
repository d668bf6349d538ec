"""The benchmark scripts run end to end (tiny sizes) and write their JSON."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))

import paper_case
import restarts
import throughput


def test_throughput_script(tmp_path):
    out = tmp_path / "t.json"
    report = throughput.main(
        [
            "--sizes",
            "16",
            "64",
            "--switched-sizes",
            "16",
            "--repeats",
            "1",
            "--numpy-sims",
            "1",
            "--design-shapes",
            "4x1",
            "2x9",
            "--compile-templates",
            "smc",
            "--compile-shape",
            "2x9",
            "--loop-overhead",
            "18",
            "--out",
            str(out),
        ]
    )
    data = json.loads(out.read_text())
    assert [r["particles"] for r in data["averaged"]] == [16, 64]
    assert data["numpy_sims_per_s"] > 0 and data["scipy_sims_per_s"] > 0
    assert report["averaged"][1]["speedup_vs_numpy"] > 1
    design = data["design_shapes"]
    assert [(r["particles"], r["members"], r["lanes"]) for r in design] == [(4, 1, 4), (2, 9, 18)]
    for r in design:  # the tuner's scoring beside J alone
        assert r["cost_only_sims_per_s"] > 0
        assert r["over_cost_only"] == pytest.approx(r["sims_per_s"] / r["cost_only_sims_per_s"])
    if throughput.numba_baseline is not None:  # the optional 'bench' extra
        assert all(r["numba_float32_sims_per_s"] > 0 for r in design)
        assert design[1]["jax_over_numba_float32"] == pytest.approx(
            design[1]["sims_per_s"] / design[1]["numba_float32_sims_per_s"]
        )
    assert data["compile_per_structure"]["rows"][0]["template"] == "smc"
    assert data["loop_overhead"][0]["lanes"] == 18


def test_paper_case_script(tmp_path, capsys):
    out = tmp_path / "p.json"
    rows = paper_case.main(
        [
            "--templates",
            "cascaded_pi",
            "--population",
            "8",
            "--generations",
            "2",
            "--polish-steps",
            "0",
            "--out",
            str(out),
        ]
    )
    assert {r["tuned_on"] for r in rows} == {"nominal", "batch"}
    assert "cascaded_pi" in capsys.readouterr().out
    assert json.loads(out.read_text())["rows"][0]["template"] == "cascaded_pi"


def test_tf_zoo_tasks_on_ray_equal_the_local_ones(tmp_path, capsys):
    """``--workers ray``: every task again as a Ray task (1 worker slot); each row, less
    its timing fields, equals the in-process row, and the rate is printed."""
    pytest.importorskip("ray")
    import across_workers
    import tf_zoo

    row = {"passed": True, "design_s": 1.0, "graded": {"overshoot": float("nan")}}
    same = across_workers.comparable({**row, "design_s": 2.0}, tf_zoo.SUITE_TIMING)
    assert same == across_workers.comparable(row, tf_zoo.SUITE_TIMING)
    assert across_workers.comparable({**row, "passed": False}, ()) != same

    out = tmp_path / "z.json"
    report = tf_zoo.main(
        [
            "--per-class",
            "2",
            "--classes",
            "fo_unstable",  # its grid search is the quickest (about 0.4 s a task)
            "--workers",
            "ray",
            "--ray-workers",
            "1",
            "--out",
            str(out),
        ]
    )
    assert len(report["tasks"]) == 2
    local, on_ray = report["workers"]["runs"]
    assert local["executor"] == "local" and on_ray["executor"] == "ray"
    assert on_ray["slots"] == 1 and on_ray["tasks"] == 2 and on_ray["processes"] == 1
    assert on_ray["equal_to_local"] and on_ray["differ"] == [] and report["workers"]["all_equal"]
    assert on_ray["tasks_per_min"] > 0 and local["tasks_per_min"] > 0
    assert json.loads(out.read_text())["workers"]["runs"][1]["equal_to_local"]
    assert "Tasks per minute" in capsys.readouterr().out


def test_design_time_counts_both_swarms_of_a_retuned_attempt():
    """A near miss's two swarms are tuning (the kept one's time is on "tuned", both on
    "retuned"); the rest of the attempt is evaluation."""
    import design_time

    def ev(t, type_, **kw):
        return {"time": t, "type": type_, **kw}

    events = [
        ev(0.0, "run_started"),
        ev(0.0, "proposal", id=0),
        ev(1.0, "check", id=0),
        # first swarm 3 s, second 5 s and kept: "tuned" carries the kept swarm's 5 s
        ev(8.5, "retuned", id=0, tune_s=5.0, first_tune_s=3.0),
        ev(10.0, "tuned", id=0, tune_s=5.0),
        ev(10.0, "round_done"),
    ]
    out = design_time.breakdown(events)
    assert out["check"] == 1.0 and out["tune"] == 8.0 and out["second swarms"] == 5.0
    assert out["evaluation"] == pytest.approx(1.0)
    # a log from before first_tune_s: the kept swarm counted twice, as then
    del events[3]["first_tune_s"]
    assert design_time.breakdown(events)["tune"] == 10.0
    # (and from before the programs' seconds: none)
    assert out["(trace)"] == out["(compile)"] == out["(load)"] == 0.0


def test_design_time_sums_the_attempts_program_seconds():
    """The trace, compile and load rows are the attempts' own figures, summed."""
    import design_time

    def attempt(i, t, seconds):
        return [
            {"time": t, "type": "proposal", "id": i},
            {"time": t + 1.0, "type": "check", "id": i},
            {
                "time": t + 4.0,
                "type": "tuned",
                "id": i,
                "tune_s": 2.0,
                "programs": {"compiled": 2, "seconds": seconds},
            },
        ]

    events = [
        {"time": 0.0, "type": "run_started"},
        *attempt(0, 0.0, {"trace": 0.5, "compile": 1.25, "load": 0.0}),
        *attempt(1, 4.0, {"trace": 0.25, "compile": 0.5, "load": 0.25}),
        {"time": 8.0, "type": "round_done"},
    ]
    out = design_time.breakdown(events)
    assert (out["(trace)"], out["(compile)"], out["(load)"]) == (0.75, 1.75, 0.25)
    assert out["tune"] == 4.0 and out["check"] == 2.0 and out["design"] == 8.0


def test_design_time_rounds_alternate_the_trees(tmp_path, monkeypatch, capsys):
    """``--against REV --rounds N``: REV and this tree alternate, each round's pair gives
    a ratio, the medians are of the rounds, and a lineage that differs in any run says so."""
    import argparse
    import contextlib

    import design_time

    order, times = [], iter([20.0, 22.0, 30.0, 27.0, 25.0, 20.0])  # REV, this, REV, this, ...
    lineage = [["SMC", 1.0]]

    def fake(tree, label, out, args, quiet=False):
        order.append(label)
        t = next(times)
        run = {"design": t, "lineage": lineage}
        return {"cold": run, "warm": {**run, "design": t / 2}}

    monkeypatch.setattr(design_time, "measure_tree", fake)
    monkeypatch.setattr(design_time.revision, "checkout", lambda rev: contextlib.nullcontext("t"))
    args = argparse.Namespace(rounds=3, report=False)
    result = design_time.alternate("abc123", tmp_path, args)
    assert order == ["abc123", "this"] * 3
    assert result["cold_design_s"] == {"abc123": [20.0, 30.0, 25.0], "this": [22.0, 27.0, 20.0]}
    assert result["median_ratio_cold"] == pytest.approx(0.9)  # of 1.1, 0.9, 0.8
    assert result["median_ratio_warm"] == pytest.approx(0.9)
    assert result["identical_lineage"]
    assert "identical in every run" in capsys.readouterr().out
    times = iter([20.0, 22.0])
    lineages = iter([[["SMC", 1.0]], [["SMC", 1.1]]])

    def differs(tree, label, out, args, quiet=False):
        run = {"design": next(times), "lineage": next(lineages)}
        return {"cold": run, "warm": run}

    monkeypatch.setattr(design_time, "measure_tree", differs)
    args.rounds = 1
    assert not design_time.alternate("abc123", tmp_path, args)["identical_lineage"]
    assert "DIFFERS" in capsys.readouterr().out


def test_restarts_script(tmp_path, capsys):
    """Three schemes per template, J per seed, the restarts never worse than their
    swarm 0 (the one-swarm run), timings beside the one-swarm baseline."""
    out = tmp_path / "r.json"
    report = restarts.main(
        [
            *("--templates", "smc", "--seeds", "2", "--swarms", "2", "--population", "4"),
            *("--generations", "2", "--repeats", "1", "--out", str(out)),
        ]
    )
    row = json.loads(out.read_text())["tune"][0]
    assert row["template"] == "smc" and row["never_worse"]
    schemes = row["schemes"]
    assert list(schemes) == ["one swarm", "2 swarms", "one swarm of 8"]
    assert schemes["one swarm"]["time_ratio"] == 1.0
    assert schemes["2 swarms"]["simulations"] == schemes["one swarm of 8"]["simulations"]
    assert all(len(s["costs"]) == 2 for s in schemes.values())
    assert report["tune"][0]["schemes"]["2 swarms"]["worst"] <= schemes["one swarm"]["worst"]
    assert "2 swarms" in capsys.readouterr().out
