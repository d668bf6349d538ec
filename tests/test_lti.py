"""Continuous-time LTI evaluation and design, checked against python-control.

The figures of :mod:`gencontrol_jax.lti.figures` (margins, Ms, the exact step response,
overshoot, settling time, final value) are compared with python-control on random loops;
every linear template's discrete law is checked to be the Tustin discretisation of the
``C(s)``, ``F(s)`` it exports; designs are re-graded with python-control alone from the
exported transfer function.
"""

import dataclasses

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import lfilter

import gencontrol_jax as gc
from gencontrol_jax.controllers import TEMPLATES
from gencontrol_jax.controllers.base import AbstractContinuous
from gencontrol_jax.lti.design import LinearSettings, LinearSpec, design_linear
from gencontrol_jax.lti.figures import LoopData, loop_figures
from gencontrol_jax.lti.systems import PlantModel, pade


def _random_loop(rng):
    order = int(rng.integers(1, 5))
    poles = -(10 ** rng.uniform(-0.5, 1.0, order))
    if rng.uniform() < 0.3:
        poles[0] = abs(poles[0]) * 0.3  # one unstable pole
    den = np.real(np.poly(poles))
    num = np.array([float(rng.uniform(0.5, 3.0)) * abs(den[-1])])
    delay = float(rng.uniform(0.02, 0.2)) if rng.uniform() < 0.4 else 0.0
    wc = float(2 * max(abs(poles)))
    kp = float(rng.uniform(0.3, 3.0))
    c = (np.array([kp, kp * wc / 5]), np.array([1.0, 0.0]))
    if rng.uniform() < 0.5:  # a lead section
        c = (np.polymul(c[0], [1 / wc, 1.0]), np.polymul(c[1], [1 / (4 * wc), 1.0]))
    return num, den, delay, c


def _grade(num, den, delay, c, t, order):
    """python-control's own figures of the loop (exact delay in the frequency domain,
    a Pade section of the same order in the time domain)."""
    p, k = control.tf(num, den), control.tf(*c)
    w = np.logspace(-4, 4, 2500)
    resp = (p * k)(1j * w) * np.exp(-1j * w * delay)
    gm, pm, *_ = control.stability_margins((np.abs(resp), np.degrees(np.unwrap(np.angle(resp))), w))
    ms = np.max(1 / np.abs(1 + resp))
    d = control.tf(*control.pade(delay, order)) if order else 1
    loop = control.feedback(p * k * d, 1)
    stable = bool(np.all(np.real(loop.poles()) < 0))
    _, y = control.step_response(loop, T=t)
    return dict(pm=pm, gm=gm, ms=ms, stable=stable, y=y, info=control.step_info(loop, T=t))


def test_pade_matches_python_control():
    for delay, n in ((0.3, 1), (0.1, 4), (2.0, 7)):
        num, den = pade(delay, n)
        ref = control.pade(delay, n)
        np.testing.assert_allclose(num, ref[0], rtol=1e-12)
        np.testing.assert_allclose(den, ref[1], rtol=1e-12)


def test_figures_match_python_control_on_random_loops():
    rng = np.random.default_rng(3)
    checked = 0
    with jax.enable_x64(True):
        run = jax.jit(loop_figures)
        for _ in range(14):
            num, den, delay, c = _random_loop(rng)
            model = PlantModel(num=num, den=den, delay=delay, pade_order=6 if delay else 0)
            data = LoopData.build(model, t_end=20.0, w_min=1e-4, w_max=1e4)
            fig = run(data, tuple(map(jnp.asarray, c)), (jnp.ones(1), jnp.ones(1))).summary()
            ref = _grade(num, den, delay, c, data.times(), model.pade_order)
            assert fig["stable"] == ref["stable"], (num, den, delay, c)
            assert fig["phase_margin"] == pytest.approx(ref["pm"], abs=0.05)
            if np.isfinite(ref["gm"]):
                assert fig["gain_margin"] == pytest.approx(ref["gm"], rel=2e-3)
            assert fig["ms"] == pytest.approx(ref["ms"], rel=2e-3)
            if ref["stable"]:
                y = np.asarray(run(data, tuple(map(jnp.asarray, c)), (jnp.ones(1), jnp.ones(1))).y)
                np.testing.assert_allclose(y, ref["y"], atol=2e-5)
                info = ref["info"]
                assert fig["final"] == pytest.approx(info["SteadyStateValue"], rel=1e-6)
                assert fig["overshoot"] == pytest.approx(info["Overshoot"] / 100, abs=1e-4)
                # python-control reports the first sample inside the band, we interpolate
                h = float(data.h)
                assert info["SettlingTime"] - h <= fig["settling_time"] <= info["SettlingTime"]
                checked += 1
    assert checked >= 6  # enough stable loops for the time-domain comparison


CONTINUOUS = [name for name, cls in TEMPLATES.items() if issubclass(cls, AbstractContinuous)]


@pytest.mark.parametrize("name", CONTINUOUS)
def test_discrete_law_is_the_tustin_of_its_transfer_functions(name):
    """What the template runs equals ``u = C(z) (F(z) r - y)`` of its export, from rest."""
    plant = gc.TransferFunctionPlant(num=[2.0], den=[1.0, 3.0, 1.0])
    ctrl = TEMPLATES[name].default(plant.design_values())
    dt = 0.01
    rng = np.random.default_rng(0)
    n = 200
    r = np.r_[0.0, 0.01 * np.cumsum(rng.normal(size=n - 1))]
    y = np.r_[0.0, 0.01 * np.cumsum(rng.normal(size=n - 1))]

    def step(state, inp):
        rk, yk = inp
        u, state = ctrl({"y": yk}, rk, state, dt)
        return state, u

    state = ctrl.init_state({"y": jnp.asarray(0.0)}, jnp.asarray(0.0))
    _, u = jax.lax.scan(step, state, (jnp.asarray(r), jnp.asarray(y)))
    tfs = ctrl.transfer_functions(dt)
    e = lfilter(*tfs.f_z, r) - y
    expected = lfilter(*tfs.c_z, e)
    np.testing.assert_allclose(
        np.asarray(u), expected, rtol=2e-4, atol=2e-5 * np.max(np.abs(expected))
    )
    # and C(s) is what the continuous evaluation uses: python-control agrees on C(j w)
    w = np.logspace(-2, 2, 50)
    cs = tfs.to_control()["C"]
    num, den = (np.asarray(v, float) for v in ctrl.feedback())
    np.testing.assert_allclose(
        cs(1j * w), np.polyval(num, 1j * w) / np.polyval(den, 1j * w), rtol=1e-6
    )


def _regrade(plant, design, spec):
    """The exported C(s) re-graded with python-control alone."""
    tfs = design.transfer_functions()
    p = control.tf(plant.num, plant.den)
    c = control.tf(*tfs.c)
    w = np.logspace(-4, 4, 2500)
    resp = (p * c)(1j * w) * np.exp(-1j * w * plant.delay)
    _, pm, *_ = control.stability_margins((np.abs(resp), np.degrees(np.unwrap(np.angle(resp))), w))
    d = control.tf(*control.pade(plant.delay, 10)) if plant.delay else 1
    loop = control.feedback(p * c * d, 1)
    _, hi = spec.settling_window
    info = control.step_info(loop, T=np.linspace(0, 3 * hi, 30001))
    return pm, bool(np.all(np.real(loop.poles()) < 0)), info


@pytest.mark.parametrize(
    ("plant", "spec"),
    [
        # open-loop unstable first order, a high phase margin (failed with the sampled loop)
        (
            gc.TransferFunctionPlant(num=[2.0], den=[1.0, -1.0]),
            LinearSpec(
                phase_margin=75, settling_time=(1.0, 1.8), overshoot=0.1, steady_state_error=0.02
            ),
        ),
        # second order with a dead time
        (
            gc.TransferFunctionPlant(num=[1.0], den=[1.0, 3.0, 2.0], delay=0.2),
            LinearSpec(
                phase_margin=60, settling_time=(3.0, 5.0), overshoot=0.05, steady_state_error=0.01
            ),
        ),
    ],
)
def test_design_meets_spec_and_the_export_regrades(plant, spec):
    design = design_linear(plant, spec, LinearSettings(population=24, generations=20))
    assert design.met, design.report()
    assert design.verdict() == "spec met (continuous loop)"
    pm, stable, info = _regrade(plant, design, spec)
    lo, hi = spec.settling_window
    assert stable
    assert pm >= spec.phase_margin
    assert lo <= info["SettlingTime"] <= hi
    assert info["Overshoot"] / 100 <= spec.overshoot
    # robust, not at an edge: inside the window by a margin
    assert lo * 1.03 <= design.figures["settling_time"] <= hi / 1.03
    d = design.discrete
    assert d.stable and abs(design.figures["phase_margin"] - d.phase_margin) < 6.0
    assert "C(s) = " in design.report() and "C(z) = " in design.report()
    # a discrete implementation that misses a limit is part of the verdict, not left out
    assert not design.discrete_failures
    broken = dataclasses.replace(
        design, discrete=dataclasses.replace(d, stable=False, phase_margin=-5.0)
    )
    text = broken.verdict()
    assert "does not" in text and "stability" in text and "phase_margin" in text


def test_a_resonance_calls_for_the_notch():
    """A lag with a lightly damped mode (zeta 0.02 at 10 rad/s): the PI alone cannot meet
    the gain margin over the resonant peak; the ladder adds the PI-notch and meets it,
    re-graded by python-control, and samples the notch finely enough to keep it."""
    from gencontrol_jax.lti.design import ladder_for, resonances
    from gencontrol_jax.lti.systems import PlantModel

    wn, zeta = 10.0, 0.02
    den = np.polymul([1.0, 1.0], [1.0, 2 * zeta * wn, wn**2])
    plant = gc.TransferFunctionPlant(num=[wn**2], den=list(den), input_limits="none")
    model = PlantModel.of(plant)
    (w_r, z_r), *_ = resonances(model)
    assert w_r == pytest.approx(wn) and z_r == pytest.approx(zeta)
    assert ladder_for(model)[:2] == (gc.controllers.PI, gc.controllers.PINotch)
    # an undamped pair (Re p = 0) is the sharpest resonance of all, not "no resonance"
    undamped = PlantModel.of(gc.TransferFunctionPlant(num=[1.0], den=[1.0, 0.0, 100.0, 0.0]))
    assert resonances(undamped) == [(pytest.approx(10.0), 0.0)]
    assert gc.controllers.PINotch in ladder_for(undamped)
    assert gc.controllers.PINotch not in ladder_for(
        PlantModel.of(gc.TransferFunctionPlant(num=[1.0], den=[1.0, 3.0, 2.0]))
    )
    spec = LinearSpec(phase_margin=55, gain_margin=8.0, settling_time=(0.6, 1.2), overshoot=0.05)
    design = design_linear(plant, spec, LinearSettings(population=24, generations=20))
    assert [a.structure for a in design.attempts] == ["PI", "PINotch"]
    assert not design.attempts[0].met
    assert design.met and design.structure == "PINotch", design.report()
    assert not design.discrete_failures, design.report()
    pm, stable, info = _regrade(plant, design, spec)
    tfs = design.transfer_functions()
    w = np.logspace(-2, 3, 20000)
    loop = (
        np.polyval(plant.num, 1j * w)
        / np.polyval(den, 1j * w)
        * np.polyval(tfs.c[0], 1j * w)
        / np.polyval(tfs.c[1], 1j * w)
    )
    above = w > 2.0  # every crossing of -180 deg beyond crossover has |L| below -8 dB
    phase = np.unwrap(np.angle(loop))
    cross = np.nonzero(above[1:] & (np.diff(np.sign(phase + np.pi)) != 0))[0]
    assert all(20 * np.log10(abs(loop[i])) <= -spec.gain_margin for i in cross)
    assert stable and pm >= spec.phase_margin
    assert 0.6 <= info["SettlingTime"] <= 1.2 and info["Overshoot"] <= 5.0


def test_an_infeasible_spec_is_reported_with_the_failing_check():
    plant = gc.TransferFunctionPlant(num=[1.0], den=[1.0, 1.0], delay=1.0)
    spec = LinearSpec(phase_margin=60, settling_time=(0.2, 0.3))  # faster than the delay
    design = design_linear(
        plant, spec, LinearSettings(structures=(gc.controllers.PI,), population=16, generations=8)
    )
    assert not design.met
    text = design.verdict()
    assert text.startswith("spec not met") and "settling_time" in text


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"phase_margin": -5}, "phase_margin"),
        ({"settling_time": (2.0, 1.0)}, "settling_time"),
        ({"settling_time": -1.0}, "settling_time"),
        ({"ms": 0.5}, "ms"),
        ({"overshoot": float("nan")}, "overshoot"),
    ],
)
def test_bad_spec_names_the_field(kwargs, word):
    with pytest.raises(ValueError, match=word):
        LinearSpec(**kwargs)


def test_robust_over_the_uncertainty_batch_and_the_cli(tmp_path, capsys):
    """``gencontrol linear`` on a config with a gain batch: every member meets the spec
    (re-graded by python-control per member), the JSON keeps C(s) and the verdict."""
    import json
    import tomllib

    from gencontrol_jax.cli import main
    from gencontrol_jax.config import PAPER_CASE
    from gencontrol_jax.lti.config import load_linear

    raw = tomllib.loads((PAPER_CASE.parent / "linear" / "unstable_first_order.toml").read_text())
    raw["linear"] = {"population": 24, "generations": 16}
    cfg = tmp_path / "lin.toml"
    cfg.write_text(_toml(raw))
    rc = main(["linear", str(cfg), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "spec met (continuous loop)" in out and "C(s) = " in out
    data = json.loads((tmp_path / "out" / "linear_design.json").read_text())
    assert data["met"] and data["transfer_functions"]["C"]
    _, members, spec, _ = load_linear(cfg)
    assert len(members) == 3
    num, den = data["transfer_functions"]["C"]
    for m in members:  # python-control alone, on each plant of the batch
        g = float(np.ravel(m.gain)[0])
        loop = control.feedback(control.tf(np.asarray(m.num) * g, m.den) * control.tf(num, den), 1)
        assert np.all(np.real(loop.poles()) < 0)
        info = control.step_info(loop, T=np.linspace(0, 6, 20001))
        lo, hi = spec.settling_window
        assert lo <= info["SettlingTime"] <= hi and info["Overshoot"] / 100 <= spec.overshoot


def _toml(raw: dict) -> str:
    lines = []
    for table, body in raw.items():
        lines.append(f"[{table}]")
        for k, v in body.items():
            lines.append(f"{k} = {v!r}".replace("'", '"').replace("(", "[").replace(")", "]"))
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    ("body", "word"),
    [
        ({"plant": {"type": "tf", "num": [1.0], "den": [1.0, 1.0]}}, "[spec] is empty"),
        (
            {"plant": {"type": "tf", "num": [1.0], "den": [1.0, 1.0]}, "spec": {"pm": 60}},
            "spec.pm",
        ),
        (
            {
                "plant": {"type": "tf", "num": [1.0], "den": [1.0, 1.0]},
                "spec": {"settling_time": [3.0, 1.0]},
            },
            "settling_time",
        ),
        (
            {
                "plant": {"type": "tf", "num": [1.0], "den": [1.0, 1.0]},
                "spec": {"phase_margin": 60},
                "linear": {"structures": ["smc"]},
            },
            "linear.structures",
        ),
        ({"plant": {"type": "boost"}, "spec": {"phase_margin": 60}}, "transfer function"),
    ],
)
def test_linear_config_errors_name_the_key(tmp_path, body, word):
    from gencontrol_jax.cli import main

    cfg = tmp_path / "bad.toml"
    cfg.write_text(_toml(body))
    from gencontrol_jax.config import ConfigError
    from gencontrol_jax.lti.config import load_linear

    with pytest.raises(ConfigError, match=word.replace("[", r"\[").replace("]", r"\]")):
        load_linear(cfg)
    assert main(["linear", str(cfg)]) == 2


def test_no_actuator_limit_and_a_refusal_with_a_suggestion():
    plant = gc.TransferFunctionPlant(num=[0.001], den=[1.0, 1.0], input_limits="none")
    assert plant.input_limits == (-np.inf, np.inf)
    ctrl = TEMPLATES["pi"].default(plant.design_values())
    res = gc.simulate(plant, ctrl, gc.step_scenario(plant, t_end=5.0), record=True)
    assert np.all(np.isfinite(np.asarray(res.trajectory["command"])))
    limited = gc.TransferFunctionPlant(num=[0.001], den=[1.0, 1.0], input_limits=(-100, 100))
    with pytest.raises(ValueError, match='input_limits = "none"'):
        limited.check_operating_point(jnp.asarray(1.0), {})
    # the default derives the range from the DC gain: 10x the steady input (1000), at
    # least +-100; a config derives it for its own reference
    auto = gc.TransferFunctionPlant(num=[0.001], den=[1.0, 1.0])
    assert auto.input_limits == (-1e4, 1e4)
    auto.check_operating_point(jnp.asarray(1.0), {})
    assert gc.TransferFunctionPlant(num=[2.0], den=[1.0, 3.0, 2.0]).input_limits == (-100, 100)
    from gencontrol_jax.config import build_config

    cfg = build_config(
        {"plant": {"type": "tf", "num": [0.001], "den": [1.0, 1.0]}, "scenario": {"reference": 5}}
    )
    assert cfg.plant.input_limits == (-5e4, 5e4)
    explicit = build_config(
        {"plant": {"type": "tf", "num": [1.0], "den": [1.0, 1.0], "input_limits": [-3, 3]}}
    )
    assert explicit.plant.input_limits == (-3, 3)
    with pytest.raises(ValueError, match="input_limits"):
        gc.TransferFunctionPlant(num=[1.0], den=[1.0, 1.0], input_limits="off")
