"""TOML configs: the shipped paper case, defaults, and one-line errors naming the key."""

import subprocess
import sys
import tomllib

import pytest

from gencontrol_jax.config import PAPER_CASE, ConfigError, build_config, load_config


def test_paper_case_config_matches_the_builtin_case(paper):
    cfg = load_config()
    plant, scenario, _ = paper
    assert cfg.scenario.n_periods == scenario.n_periods
    assert cfg.scenario.segment_starts == scenario.segment_starts
    assert float(cfg.plant.capacitance) == pytest.approx(float(plant.capacitance))
    assert cfg.batch[0].inductance.shape == (9,)
    assert cfg.objective.spec.value("overshoot") == pytest.approx(0.05)
    assert cfg.design["start"] == "smc"
    assert build_config({}).design.get("start") is None  # the family picks: smc on a boost


def test_every_option_has_a_default():
    cfg = build_config({})
    assert cfg.batch is None and cfg.scenario.t_end == pytest.approx(0.75)
    assert cfg.objective.spec.value("steady_state_error") == pytest.approx(0.02)


@pytest.mark.parametrize(
    ("table", "key", "value", "message"),
    [
        ("plant", "capacitance", -1100e-6, "plant.capacitance must be > 0 F"),
        ("plant", "inductanse", 1e-3, "unknown key plant.inductanse"),
        ("spec", "overshoot", -0.05, "spec.overshoot must be > 0"),
        ("spec", "bandwidth_hz", 0.01, "unknown key spec.bandwidth_hz"),
        ("spec", "settling_time", {"limit": -1.0}, r"spec.settling_time must be > 0 \(in s\)"),
        ("spec", "settling_time", {"limit": 0.1, "band": "2 A"}, "is in A, but the output is in V"),
        ("spec", "settling_time", {"limit": 0.1, "segments": "load"}, "segments must name"),
        ("spec", "settling_time", {"limt": 0.1}, "takes keys limit, band, segments"),
        ("spec", "recovery_time", [{"limit": 0.1}, "x"], r"spec.recovery_time\[1\] must be"),
        ("spec", "steady_window", "tail", "spec.steady_window must be a number"),
        ("scenario", "reference", 40.0, "scenario.reference 40 V is not above the input voltage"),
        ("design", "population", 0, "design.population must be >= 1"),
        ("design", "generations", "many", "design.generations must be int"),
        ("design", "swarms", 0, "design.swarms must be >= 1"),
        ("uncertainty", "inductance", 1.5, "uncertainty.inductance must be a relative"),
        ("weights", "itae", -1.0, "weights.itae must be >= 0"),
        ("llm", "modle", "openai/gpt-4o", "unknown key llm.modle"),
    ],
)
def test_bad_values_name_the_key(table, key, value, message):
    raw = tomllib.loads(PAPER_CASE.read_text())
    raw.setdefault(table, {})[key] = value
    with pytest.raises(ConfigError, match=message):
        build_config(raw)


def test_spec_tables_per_segment_and_band():
    """A spec as engineers write it: start-up within 150 ms to 2 %, back within 1 % in
    50 ms after a load step, the steady-state error over the last 20 % of a segment."""
    raw = tomllib.loads(PAPER_CASE.read_text())
    raw["spec"] = tomllib.loads(
        """
        overshoot = 0.05
        peak_deviation = 0.03
        steady_state_error = 0.01
        steady_window = 0.2
        settling_time = {limit = 0.15, band = "2 %", segments = "startup"}
        recovery_time = {limit = 0.05, band = "1 %"}
        effort_activity = [{limit = 50.0}]
        """
    )
    spec = build_config(raw).objective.spec
    keys = [r.key for r in spec.limits()]
    assert keys == [
        "overshoot",
        "peak_deviation",
        "steady_state_error",
        "settling_time[startup]",
        "recovery_time[1 %]",
        "effort_activity",
    ]
    assert spec.steady_window == 0.2
    assert spec.describe("recovery_time[1 %]") == "recovery time (1 % band) < 0.05 s"
    cfg = spec.metrics_config()
    assert [b.describe() for b in cfg.settling_bands] == ["2 %", "1 %"]
    assert cfg.steady_window == 0.2


def test_unknown_table():
    with pytest.raises(ConfigError, match=r"unknown table \[plnat\]"):
        build_config({"plnat": {}})


def test_cli_bad_config_exits_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER_CASE.read_text().replace("capacitance = 1100e-6", "capacitance = -1e-3"))
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "gencontrol_jax.cli",
            "design",
            str(bad),
            "--out",
            str(tmp_path / "run"),
        ],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2
    assert res.stderr.strip() == ("gencontrol: error: plant.capacitance must be > 0 F, got -0.001")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("kind", sorted(__import__("gencontrol_jax").plants.PLANTS))
def test_every_registered_plant_builds_from_its_type_alone(kind):
    """``{plant = {type = NAME}}`` is the plant's own default case (parameters and
    scenario from its class), whatever the paper's boost defaults are."""
    from gencontrol_jax.plants import PLANTS

    cfg = build_config({"plant": {"type": kind}})
    cls = PLANTS[kind]
    assert type(cfg.plant) is cls
    case = cls.default_case
    if "t_end" in case.scenario:
        assert cfg.scenario.t_end == pytest.approx(case.scenario["t_end"])
    r0, _ = cfg.scenario.signals(0)
    assert float(r0) == pytest.approx(case.scenario["reference"])


def test_a_partial_plant_table_keeps_the_other_defaults():
    cfg = build_config({"plant": {"type": "buck", "inductance": 220e-6}})
    assert float(cfg.plant.inductance) == pytest.approx(220e-6)
    assert float(cfg.plant.switching_frequency) == pytest.approx(50e3)  # the buck's default
    assert cfg.scenario.control_period == pytest.approx(1 / 50e3)
    cfg = build_config({"plant": {"type": "boost", "duty_max": 0.9}})
    assert float(cfg.plant.capacitance) == pytest.approx(1100e-6)


def test_bad_inputs_are_one_line_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"scenario.load_resistance must be > 0 ohm .* got 0$"):
        build_config({"scenario": {"load_resistance": [[0, 0.0]]}})
    with pytest.raises(ConfigError, match=r"scenario.input_voltage must be > 0 V"):
        build_config({"scenario": {"input_voltage": -5.0}})
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)
    with pytest.raises(ConfigError, match=r"plant.type must be one of"):
        build_config({"plant": {"type": "flyback"}})
    with pytest.raises(ConfigError, match=r"unknown key plant.capacitance; dc_motor takes"):
        build_config({"plant": {"type": "dc_motor", "capacitance": 1e-3}})
    with pytest.raises(ConfigError, match=r"design.baselines must be a list of strings"):
        build_config({"design": {"baselines": [1, 2]}})


def test_design_and_llm_keys_are_the_classes_fields():
    """The config accepts exactly the fields of DesignSettings and LLMPolicy (generated,
    not a hand-kept list)."""
    import dataclasses

    from gencontrol_jax.config import _design_keys, _llm_keys
    from gencontrol_jax.search import DesignSettings

    assert set(_design_keys()) == {f.name for f in dataclasses.fields(DesignSettings)}
    assert {"model", "api_base", "n_candidates", "temperature", "max_history"} <= set(_llm_keys())
    cfg = build_config({"design": {"max_cost_usd": 0.5, "retune_near_miss": False}})
    assert DesignSettings(**cfg.design).max_cost_usd == 0.5


def test_exogenous_signals_keep_the_plants_order():
    """The scenario's exogenous signals follow the plant's own order in every process
    (they were built from a set, so the prompt's line changed with the hash seed)."""
    import subprocess
    import sys

    code = (
        "from gencontrol_jax.config import load_config\n"
        "print(list(load_config(None).scenario.exogenous))\n"
    )
    outs = {
        subprocess.run(
            [sys.executable, "-c", code],
            env={**__import__("os").environ, "PYTHONHASHSEED": str(seed)},
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        for seed in range(6)
    }
    assert len(outs) == 1, outs
    from gencontrol_jax.config import load_config

    plant = load_config(None).plant
    assert outs.pop() == str([n for n in plant.exogenous_names])
