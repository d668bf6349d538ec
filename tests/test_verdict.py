"""The verdict is the conjunction of every check: a controller that passes the averaged
model but fails the switched one is reported as not meeting the spec, and says why."""

import json

import numpy as np
import pytest
from _toy_plants import ConstantInput, SecondOrder

import gencontrol_jax as gc
from gencontrol_jax.controllers import gain
from gencontrol_jax.integrators import Diffrax
from gencontrol_jax.search import DesignSettings, design
from gencontrol_jax.search.diagnosis import Diagnosis
from gencontrol_jax.verdict import Check, CheckKind, Failure, Verdict, verify

# A current-programmed law with a fixed current reference and no voltage integral:
# on the averaged model it holds i_L = v_ref^2 / (R v_in) = 4 A, hence exactly 100 V at
# 50 ohm. On the switched model the current sampled at the start of the period is the
# valley of the ripple (1.25 A pk-pk), so the average current settles 0.62 A higher and
# the output at sqrt(R v_in (4 + 0.62)) = 107.5 V: a 7.5 % steady-state error.
VALLEY_LAW = """
import equinox as eqx
import jax.numpy as jnp

from gencontrol_jax.controllers.base import AbstractController, Bound, gain, nominal_value


class FixedCurrentReference(AbstractController):
    k: jnp.ndarray
    r_nom: float = eqx.field(static=True, default=50.0)

    def bounds(self):
        return {"k": Bound(0.005, 0.05, log=True, unit="1/A")}

    @classmethod
    def default(cls, nominal):
        return cls(k=gain(0.02), r_nom=nominal_value(nominal, "load_resistance", "law"))

    def init_state(self, meas, ref):
        return {}

    def __call__(self, meas, ref, state, dt):
        i_ref = ref**2 / (self.r_nom * meas["v_in"])
        d = 1.0 - meas["v_in"] / jnp.maximum(meas["v_out"], 1.0) - self.k * (meas["i_L"] - i_ref)
        return d, state
"""


@pytest.fixture(scope="module")
def constant_load_case():
    plant = gc.BoostAveraged(inductance=1e-3, capacitance=1100e-6, switching_frequency=20e3)
    scenario = gc.Scenario.build(
        t_end=0.15,
        control_period=50e-6,
        reference=100.0,
        exogenous={"input_voltage": 50.0, "load_resistance": 50.0},
    )
    return plant, scenario


def test_passes_averaged_fails_switched_and_the_run_says_so(tmp_path, constant_load_case):
    plant, scenario = constant_load_case
    res = design(
        plant,
        scenario,
        run_dir=tmp_path / "run",
        settings=DesignSettings(
            start=VALLEY_LAW, population=8, generations=4, max_attempts=1, baselines=()
        ),
    )
    best = res.best
    v = best.diagnosis.verdict
    nominal = v.get(CheckKind.NOMINAL)
    switched = v.get(CheckKind.SWITCHED)
    assert nominal.passed  # the averaged model meets the spec ...
    assert not switched.passed  # ... the switched model does not
    ess = next(f for f in switched.failures if f.key == "steady_state_error")
    assert 0.05 < ess.value < 0.10  # the valley-sampling error, about 7.5 %
    assert not best.diagnosis.passed and not v.passed
    text = v.text()
    assert text.startswith("spec not met: fails on the switched model")
    assert "steady-state error" in text and "limit < 2 %" in text
    assert best.diagnosis.has("fails_switched_model")
    assert "spec met" not in res.stop_reason
    # the event log and the report carry the same verdict
    events = [json.loads(x) for x in (res.run_dir / "events.jsonl").read_text().splitlines()]
    finished = next(e for e in events if e["type"] == "finished")
    assert finished["verdict"]["passed"] is False
    assert "fails on the switched model" in finished["verdict"]["text"]
    from gencontrol_jax.report import build_report

    md = build_report(res.run_dir)["markdown"].read_text()
    assert "spec not met: fails on the switched model" in md
    assert "## J by term" in md


def test_a_good_design_passes_every_check(constant_load_case, nominal):
    plant, scenario = constant_load_case
    nom = gc.nominal_values(plant, scenario)
    problem = gc.Problem.build(plant, scenario)
    ctrl = gc.get_template("cascaded_pi").default(nom)
    checks = verify(problem, ctrl)
    kinds = [c.kind for c in checks]
    assert kinds == [CheckKind.SWITCHED, CheckKind.REFERENCE_SOLVER, CheckKind.SOLVER_AGREEMENT]
    assert all(c.passed for c in checks), [c.describe() for c in checks]
    verdict = Verdict((Check(CheckKind.NOMINAL, True, 1.0),)).with_checks(checks)
    assert verdict.passed and verdict.text().startswith("spec met (checked on nominal case")


def test_the_checks_run_in_threads_give_the_serial_evaluations(constant_load_case, nominal):
    """verify() runs the switched model and the reference solve in two threads: each
    check's J is the bits of the same evaluation run alone, in this thread."""
    from gencontrol_jax.integrators import RK4

    plant, scenario = constant_load_case
    problem = gc.Problem.build(plant, scenario)
    ctrl = gc.get_template("cascaded_pi").default(gc.nominal_values(plant, scenario))
    by_kind = {c.kind: c for c in verify(problem, ctrl)}
    switched = problem.replace(plants=problem.plants.switched(), integrator=RK4(substeps=2))
    reference = problem.replace(integrator=Diffrax(rtol=1e-6, atol=1e-6))
    assert by_kind[CheckKind.SWITCHED].cost == gc.evaluate(switched, ctrl).cost
    assert by_kind[CheckKind.REFERENCE_SOLVER].cost == gc.evaluate(reference, ctrl).cost


def test_verify_in_threads_keeps_the_callers_float64(constant_load_case):
    """Inside ``jax.enable_x64`` (a setting of the calling thread only) the threaded
    checks run in float64 too: each J is the serial float64 evaluation's."""
    import jax

    from gencontrol_jax.integrators import RK4
    from gencontrol_jax.verdict import to_float64

    plant, scenario = constant_load_case
    problem = gc.Problem.build(plant, scenario)
    ctrl = gc.get_template("cascaded_pi").default(gc.nominal_values(plant, scenario))
    with jax.enable_x64(True):
        p64, c64 = to_float64((problem, ctrl))
        by_kind = {c.kind: c for c in verify(p64, c64)}
        switched = p64.replace(plants=p64.plants.switched(), integrator=RK4(substeps=2))
        reference = p64.replace(integrator=Diffrax(rtol=1e-6, atol=1e-6))
        assert by_kind[CheckKind.SWITCHED].cost == gc.evaluate(switched, c64).cost
        assert by_kind[CheckKind.REFERENCE_SOLVER].cost == gc.evaluate(reference, c64).cost
    assert (
        by_kind[CheckKind.REFERENCE_SOLVER].cost
        != gc.evaluate(problem.replace(integrator=Diffrax(rtol=1e-6, atol=1e-6)), ctrl).cost
    )  # float64 is not float32 here: the comparison above can tell them apart


def test_a_failed_reference_solve_fails_the_check():
    plant = SecondOrder(omega=10.0, zeta=0.5)
    sc = gc.Scenario.build(t_end=1.0, control_period=1e-2, reference=1.0, exogenous={})
    problem = gc.Problem.build(plant, sc)
    tight = Diffrax(rtol=1e-12, atol=1e-12, max_steps=2)
    checks = verify(problem, ConstantInput(u=gain(1.0)), reference=tight)
    ref = next(c for c in checks if c.kind is CheckKind.REFERENCE_SOLVER)
    assert not ref.passed
    assert "the solver failed in" in ref.describe()


def test_solver_disagreement_is_a_finding():
    """One RK4 step per period is far too coarse for a 4000 rad/s mode sampled at 1 kHz;
    the reference solver tells the difference."""
    plant = SecondOrder(omega=4000.0, zeta=0.5)
    sc = gc.Scenario.build(t_end=0.05, control_period=1e-3, reference=1.0, exogenous={})
    problem = gc.Problem.build(plant, sc)
    checks = verify(problem, ConstantInput(u=gain(1.0)))
    agree = next(c for c in checks if c.kind is CheckKind.SOLVER_AGREEMENT)
    assert not agree.passed
    assert "too coarse" in agree.detail
    d = Diagnosis(False, False, 1.0, {}).with_checks(checks)
    assert d.has("solver_mismatch")


def test_verdict_round_trips_and_pending_is_not_met():
    f = Failure("overshoot", "overshoot < 5 % of the reference", 0.198, 0.05, fraction=True)
    v = Verdict(
        (Check(CheckKind.NOMINAL, True, 1.0), Check(CheckKind.SWITCHED, False, 1274.0, (f,))),
    )
    assert not v.passed
    assert v.text() == ("spec not met: fails on the switched model: overshoot 19.8 % (limit < 5 %)")
    assert Verdict.from_dict(json.loads(json.dumps(v.to_dict()))) == v
    pending = Verdict((Check(CheckKind.NOMINAL, True, 1.0),), (CheckKind.SWITCHED,))
    assert not pending.passed
    assert "not verified" in pending.text()


def test_float64_verification_agrees_with_float32(paper, nominal):
    problem = gc.Problem.build(*paper)
    ctrl = gc.get_template("cascaded_pi").default(nominal)
    checks = verify(problem, ctrl, precision="float64")
    f64 = next(c for c in checks if c.kind is CheckKind.FLOAT64)
    assert f64.passed, f64.describe()
    j32 = gc.evaluate(problem, ctrl).cost
    assert np.isclose(f64.cost, j32, rtol=1e-3)


@pytest.mark.parametrize(
    "name",
    ["paper_case", "boost_cpl", "buck_boost", "dc_motor", "pmsm", "tf_second_order_delay"],
)
def test_float32_search_agrees_with_float64_on_every_shipped_case(name):
    """The search runs in float32; a float64 re-run of the same loop (every array cast)
    moves J by less than 1e-3 relative (measured: < 3e-5) and not the verdict."""
    import jax

    from gencontrol_jax.config import PAPER_CASE, load_config
    from gencontrol_jax.verdict import to_float64

    cfg = load_config(PAPER_CASE.parent / f"{name}.toml")
    nom = gc.nominal_values(cfg.plant, cfg.scenario)
    ctrl = gc.get_template(cfg.design.get("start", "smc")).default(nom)
    problem = gc.Problem.build(cfg.plant, cfg.scenario, objective=cfg.objective)
    e32 = gc.evaluate(problem, ctrl)
    with jax.enable_x64(True):
        p64, c64 = to_float64((problem, ctrl))
        assert p64.plants.__dataclass_fields__  # a real cast, not a no-op
        e64 = gc.evaluate(p64, c64)
        assert np.asarray(e64.metrics.itae).dtype == np.float64
    assert e32.cost == pytest.approx(e64.cost, rel=1e-3)
    assert e32.passed == e64.passed
