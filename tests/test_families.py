"""Any converter, offline: from the family's own first rung, the rule policy designs a
controller for every registered converter (a load step and an input-voltage step) that
is at least as good as a textbook hand-tuned cascaded PI, verified on the switched model.

The reference controller is written here the way an engineer would: average current
mode, inner loop crossing over at f_sw / 10 (``kpi = w_i L / V_sw`` from
``di_L/dd = V_sw / (s L)``), outer loop 5x slower (``kpv = w_v C / share`` from
``dv/di_L = share / (s C)``), integral corners a decade below each crossover. The spec
of each case is the hand-tuned loop's own figures on the switched model, with a margin
of 1.5x and floors (2 % overshoot, 2 % peak deviation, 1 % steady-state error).
"""

import math

import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.config import build_config
from gencontrol_jax.controllers import CascadedPI, gain
from gencontrol_jax.search import DesignSettings, design
from gencontrol_jax.search.policies import default_start

CASES = {
    "boost": {
        "t_end": 0.4,
        "load_resistance": [[0.0, 50.0], [0.15, 100.0]],
        "input_voltage": [[0.0, 50.0], [0.3, 45.0]],
    },
    "boost_cpl": {
        "t_end": 0.4,
        "load_power": [[0.0, 100.0], [0.15, 200.0]],
        "input_voltage": [[0.0, 50.0], [0.3, 45.0]],
    },
    "buck": {},  # the default buck case has both steps already
    "buck_boost": {
        "t_end": 0.15,
        "load_resistance": [[0.0, 24.0], [0.05, 12.0]],
        "input_voltage": [[0.0, 24.0], [0.1, 20.0]],
    },
}
# the offline design's budget (also benchmarks/families.py)
SETTINGS = DesignSettings(
    population=16,
    generations=10,
    max_attempts=6,
    extra_rounds=0,
    baselines=(),
    retune_near_miss=False,
)
SPEC_KEYS = ("overshoot", "peak_deviation", "steady_state_error")
FLOORS = {"overshoot": 0.02, "peak_deviation": 0.02, "steady_state_error": 0.01}


def hand_tuned(plant, nominal) -> CascadedPI:
    length, cap, f_sw = (
        float(getattr(plant, k)) for k in ("inductance", "capacitance", "switching_frequency")
    )
    v_in, v = nominal["input_voltage"], abs(nominal["reference"])
    topology = plant.topology
    d = float(topology.ideal_duty(v_in, v))
    w_i = 2 * math.pi * f_sw / 10
    w_v = w_i / 5
    v_sw = {"boost": v, "buck": v_in, "buck_boost": v_in + v}[topology.value]
    share = {"boost": 1 - d, "buck": 1.0, "buck_boost": 1 - d}[topology.value]
    kpi, kpv = w_i * length / v_sw, w_v * cap / share
    template = CascadedPI.default(nominal)
    return CascadedPI(
        kpv=gain(kpv),
        kiv=gain(kpv * w_v / 10),
        kpi=gain(kpi),
        kii=gain(kpi * w_i / 10),
        topology=template.topology,
        r_nom=template.r_nom,
        i_max=template.i_max,
        duty_min=template.duty_min,
        duty_max=template.duty_max,
    )


def case(kind):
    """The case's config, and the spec set from the hand-tuned loop's switched figures."""
    cfg = build_config({"plant": {"type": kind}, "scenario": CASES[kind]})
    nominal = gc.nominal_values(cfg.plant, cfg.scenario)
    ref = hand_tuned(cfg.plant, nominal)
    figures = gc.simulate(cfg.plant.switched(), ref, cfg.scenario).metrics.summary()
    spec = {k: max(1.5 * float(figures[k]), FLOORS[k]) for k in SPEC_KEYS}
    return cfg, spec, figures


@pytest.mark.slow
@pytest.mark.parametrize("kind", sorted(CASES))
def test_offline_design_matches_a_hand_tuned_cascade_on_every_converter(tmp_path, kind):
    cfg, limits, figures = case(kind)
    assert not figures["diverged"]
    spec = gc.Spec(**limits)
    objective = gc.Objective(spec=spec, weights=cfg.objective.weights)
    res = design(
        cfg.plant, cfg.scenario, run_dir=tmp_path / kind, objective=objective, settings=SETTINGS
    )
    first = res.history.attempts[0]
    assert first.class_name == gc.get_template(default_start(cfg.plant)).__name__
    best = res.best
    verdict = best.diagnosis.verdict
    assert verdict.passed, f"{kind}: {verdict.text()}"
    kinds = {c.kind for c in verdict.checks}
    assert gc.CheckKind.SWITCHED in kinds and all(c.passed for c in verdict.checks)
    switched = gc.simulate(cfg.plant.switched(), res.controller, cfg.scenario).metrics
    summary = switched.summary()
    for k in SPEC_KEYS:  # at least as good as the spec the hand-tuned loop sets
        assert float(summary[k]) < limits[k], (kind, k, summary[k], limits[k])
    assert np.isfinite(best.cost)


def test_a_candidate_for_another_family_is_rejected_with_its_reason(paper):
    """A candidate declares the family it is written for; on another plant it is a
    failed attempt naming both, before anything is traced."""
    from gencontrol_jax.search.attempt import AttemptJob, run_attempt
    from gencontrol_jax.tuning import Problem

    source = (
        gc.template_source("pi_voltage")
        .replace("    family = AbstractConverter", "    family = AbstractBuck")
        .replace("    AbstractConverter,\n", "    AbstractBuck,\n")
    )
    problems = {"nominal": Problem.build(*paper), "batch": None}
    job = AttemptJob(source=source, aid=0, seed=0, population=4, generations=1)
    out = run_attempt(job, problems, paper.nominal_values(), lambda *a, **k: None)
    assert not out["ok"] and out["stage"] == "smoke"
    assert (
        out["reason"] == "PIVoltage is written for AbstractBuck plants; the plant is a "
        "BoostAveraged"
    )
