"""The benchmark scripts run end to end (tiny sizes) and write their JSON."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "benchmarks"))

import paper_case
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
