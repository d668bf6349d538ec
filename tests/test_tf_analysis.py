"""Transfer-function plants, exact delay, Tustin templates and the linear loop analysis.

python-control (a test dependency only) is the independent reference: the plant is
discretised there with its own ZOH (``c2d``), the controllers are rebuilt from their
stated Tustin formulas, and margins, poles and step-response figures are compared.
"""

import warnings

import control as ct
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _toy_plants import ConstantInput

import gencontrol_jax as gc
from gencontrol_jax.analysis import analyse, linearise, loop_figures, operating_point
from gencontrol_jax.analysis.linearise import solve_small, spectral_radius
from gencontrol_jax.controllers import AbstractController, Bound, gain
from gencontrol_jax.metrics import step_response_metrics
from gencontrol_jax.plants import TransferFunctionPlant
from gencontrol_jax.scenario import nominal_values, step_scenario


def _open_loop(plant, u, dt, t_end):
    sc = step_scenario(plant, t_end=t_end, control_period=dt)
    res = gc.simulate(plant, ConstantInput(u=gain(u)), sc, record=True)
    return np.asarray(res.trajectory["time"]), np.asarray(res.trajectory["output"])


# --- plant construction and validation -------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(num=[1.0, 2.0, 3.0], den=[1.0, 1.0]), "improper"),
        (dict(num=[1.0], den=[1.0]), "order must be 1 to 6"),
        (dict(num=[1.0], den=[1.0] * 8), "order must be 1 to 6"),
        (dict(num=[1.0], den=[0.0, 0.0]), "identically zero"),
        (dict(num=[1.0], den=[1.0, np.nan]), "finite"),
        (dict(num=[1.0], den=[1.0, 1.0], delay=-0.1), "delay must be >= 0"),
        (dict(num=[1.0], den=[1.0, 1.0], input_limits=(1.0, 2.0)), "low < 0 < high"),
        (dict(num="abc", den=[1.0, 1.0]), "list of numbers"),
    ],
)
def test_bad_transfer_functions_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TransferFunctionPlant(**kwargs)


def test_unreachable_references_are_refused():
    # a zero at s = 0: no constant input holds a nonzero output
    with pytest.raises(ValueError, match="DC gain 0"):
        step_scenario(TransferFunctionPlant(num=[1.0, 0.0], den=[1.0, 1.0]))
    # DC gain 0.1 with |u| <= 5: a unit output needs u = 10
    with pytest.raises(ValueError, match="outside the input limits"):
        step_scenario(TransferFunctionPlant(num=[0.1], den=[1.0, 1.0], input_limits=(-5, 5)))


def test_period_from_fastest_dynamics_and_whole_delay():
    p = TransferFunctionPlant(num=[2.0], den=[1.0, 3.0, 2.0], delay=0.13)
    dt = p.suggested_period()
    assert dt <= 0.05 / 2.0 + 1e-12  # fastest pole at -2
    assert abs(p.delay / dt - round(p.delay / dt)) < 1e-9  # a whole number of periods
    assert p.order == 2 and not p.feedthrough and p.dc_gain() == pytest.approx(1.0)


# --- simulation: exact delay, feedthrough, unstable --------------------------------------


@pytest.mark.parametrize("delay", [0.0, 0.2, 0.23])  # none, whole periods, fractional
def test_open_loop_step_matches_the_analytic_response(delay):
    # G = 2 / ((s + 1)(s + 2)): y = u (1 - 2 e^-tau + e^-2tau), tau = t - delay
    plant = TransferFunctionPlant(num=[2.0], den=[1.0, 3.0, 2.0], delay=delay)
    t, y = _open_loop(plant, 0.5, 0.02, 6.0)
    tau = np.maximum(t - delay, 0.0)
    exact = 0.5 * (1 - 2 * np.exp(-tau) + np.exp(-2 * tau))
    np.testing.assert_allclose(y, exact, atol=2e-6)


def test_proper_plant_sees_the_held_input_directly():
    # G = (s + 2) / (s + 1) = 1 + 1 / (s + 1): step response 2 - e^-t from the held input
    plant = TransferFunctionPlant(num=[1.0, 2.0], den=[1.0, 1.0])
    assert plant.feedthrough
    t, y = _open_loop(plant, 1.0, 0.01, 3.0)
    assert y[0] == 0.0  # before the first period the plant saw its rest input
    np.testing.assert_allclose(y[1:], 2.0 - np.exp(-t[1:]), atol=1e-6)


def test_unstable_plant_grows_and_is_flagged():
    plant = TransferFunctionPlant(num=[1.0], den=[1.0, -1.0])
    t, y = _open_loop(plant, 0.01, 0.01, 2.0)
    np.testing.assert_allclose(y, 0.01 * (np.exp(t) - 1.0), rtol=1e-5, atol=1e-9)


# --- linear analysis against python-control ----------------------------------------------

PLANTS = {
    "second order + delay": dict(num=[2.0], den=[1.0, 3.0, 2.0], delay=0.1),
    "lightly damped": dict(num=[1.0], den=[1.0, 0.4, 1.0]),
    "unstable first order": dict(num=[2.0], den=[1.0, -0.5], delay=0.05),
    "third order proper": dict(num=[0.1, 1.0, 1.0], den=[1.0, 3.0, 3.0, 1.0]),
    "integrating": dict(num=[1.0], den=[1.0, 1.0, 0.0]),
}


def _reference_controller(name, c, dt):
    """The template's discrete transfer function rebuilt from its docstring formulas."""
    integ = ct.tf([dt / 2, dt / 2], [1.0, -1.0], dt)  # Tustin 1/s
    sign = c.sign
    if name == "pi":
        return sign * float(c.kp) * (1 + float(c.wi) * integ)
    if name in ("pid", "pid_2dof"):
        n = c.n_filter
        deriv = ct.sample_system(ct.tf([n, 0.0], [1.0, n * float(c.wd)]), dt, "tustin")
        k_e = sign * float(c.kp) * (1 + float(c.wi) * integ)  # acts on e = r - y
        k_y = sign * float(c.kp) * deriv  # acts on -y
        return k_e + k_y
    if name == "lead_lag":
        a, wz = float(c.alpha), float(c.wz)
        lead = ct.sample_system(ct.tf([a, a * wz], [1.0, a * wz]), dt, "tustin")
        return sign * float(c.k) * lead * (1 + float(c.wl) * integ)


def _ct_loop(plant, dt, k):
    m = round(plant.delay / dt)
    assert abs(plant.delay - m * dt) < 1e-9
    p_d = ct.c2d(ct.tf(list(plant.num), list(plant.den)), dt, "zoh")
    if m:
        p_d = p_d * ct.tf([1.0], [1.0] + [0.0] * m, dt)
    return k * p_d


@pytest.mark.parametrize("plant_name", sorted(PLANTS))
@pytest.mark.parametrize("template", ["pi", "pid", "lead_lag", "pid_2dof"])
def test_margins_and_poles_agree_with_python_control(plant_name, template):
    plant = TransferFunctionPlant(**PLANTS[plant_name])
    sc = step_scenario(plant, t_end=20.0)
    ctrl = gc.get_template(template).default(nominal_values(plant, sc))
    a = analyse(plant, ctrl, sc)
    if not a.stable:  # the default gain does not stabilise the unstable plant: raise it
        name = "kp" if hasattr(ctrl, "kp") else "k"
        for factor in (2.0, 4.0, 8.0):
            c2 = eqx.tree_at(lambda c: getattr(c, name), ctrl, getattr(ctrl, name) * factor)
            a = analyse(plant, c2, sc)
            if a.stable:
                ctrl = c2
                break
    # linearised at a settled operating point (not saturated), as a design is
    assert a.stable
    k = _reference_controller(template, ctrl, sc.control_period)
    loop = _ct_loop(plant, sc.control_period, k)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, pm, *_ = ct.stability_margins(loop, returnall=False)
    assert a.phase_margin == pytest.approx(pm, abs=0.5), (a.summary(), pm)
    if np.isfinite(gm) and gm > 0:
        assert a.gain_margin_db == pytest.approx(20 * np.log10(gm), abs=0.1)
    else:
        # python-control's polynomial method does not count a crossing of the negative
        # real axis at the Nyquist frequency itself (z = -1); this analysis does
        nyquist = np.pi / sc.control_period
        assert not np.isfinite(a.gain_margin_db) or a.phase_crossover == pytest.approx(nyquist)
        assert np.real(loop(-1.0)) < 0 if np.isfinite(a.gain_margin_db) else True
    cl = ct.feedback(loop, 1)
    ref = np.sort(np.abs(ct.poles(cl)))[::-1]
    ours = np.sort(np.abs(a.poles_z))[::-1]
    # python-control's closed loop is minimal-ish; compare the slowest poles
    np.testing.assert_allclose(ours[:3], ref[:3], atol=2e-4)
    assert a.stable == bool(np.all(np.abs(ct.poles(cl)) < 1))


def test_hot_path_figures_agree_with_the_refined_analysis():
    plant = TransferFunctionPlant(**PLANTS["second order + delay"])
    sc = step_scenario(plant, t_end=20.0)
    ctrl = gc.get_template("pid").default(nominal_values(plant, sc))
    a = analyse(plant, ctrl, sc)
    op = operating_point(plant, ctrl, sc)
    fig = loop_figures(linearise(plant, ctrl, op, sc.control_period))
    assert float(fig.phase_margin) == pytest.approx(a.phase_margin, abs=0.5)
    assert float(fig.gain_margin) == pytest.approx(a.gain_margin_db, abs=0.2)
    assert float(fig.sensitivity_peak) == pytest.approx(a.sensitivity_peak, rel=0.02)
    assert float(fig.spectral_radius) == pytest.approx(np.max(np.abs(a.poles_z)), abs=1e-4)
    assert float(fig.max_pole_real) == pytest.approx(a.max_pole_real, rel=1e-2)


def test_spectral_radius_and_small_solve_match_numpy():
    rng = np.random.default_rng(0)
    for n in (1, 3, 6, 9):
        a = rng.normal(size=(n, n)) / np.sqrt(n)
        rho = float(spectral_radius(jnp.asarray(a)))
        assert rho == pytest.approx(np.max(np.abs(np.linalg.eigvals(a))), rel=1e-4)
        m = rng.normal(size=(4, n, n)) + 1j * rng.normal(size=(4, n, n))
        b = rng.normal(size=(4, n, 2)).astype(complex)
        np.testing.assert_allclose(
            np.asarray(solve_small(jnp.asarray(m, jnp.complex64), jnp.asarray(b, jnp.complex64))),
            np.linalg.solve(m, b),
            rtol=2e-3,
            atol=2e-4,
        )


def test_constant_controller_states_are_not_marginal_poles():
    # a controller state that only holds its initial value (row = unit vector) must not
    # read as a pole at z = 1
    class HoldsY0(AbstractController):
        kp: jax.Array

        @classmethod
        def default(cls, nominal):
            return cls(kp=gain(1.0))

        def bounds(self):
            return {"kp": Bound(0.0, 10.0)}

        def init_state(self, meas, ref):
            return {"y0": meas["y"], "z": jnp.zeros(())}

        def __call__(self, meas, ref, state, dt):
            e = ref - meas["y"]
            z = state["z"] + e * dt
            return self.kp * (e + z), {"y0": state["y0"], "z": z}

    plant = TransferFunctionPlant(num=[1.0], den=[1.0, 1.0])
    sc = step_scenario(plant, t_end=10.0)
    a = analyse(plant, HoldsY0(kp=gain(1.0)), sc)
    assert a.stable and np.max(np.abs(a.poles_z)) < 0.999


# --- step-response metrics -----------------------------------------------------------------


@pytest.mark.parametrize("zeta", [0.3, 0.7, 1.2])
def test_step_metrics_agree_with_step_info(zeta):
    dt = 0.01
    sys = ct.c2d(ct.tf([1.0], [1.0, 2 * zeta, 1.0]), dt, "zoh")
    t = np.arange(0, 30.0, dt)
    _, y = ct.step_response(sys, t)
    info = ct.step_info(sys, timepts=t, final_output=1.0)
    ours = {k: float(v) for k, v in step_response_metrics(jnp.asarray(y), dt, final=1.0).items()}
    assert ours["rise_time"] == pytest.approx(info["RiseTime"], abs=1e-6)
    assert ours["settling_time"] == pytest.approx(info["SettlingTime"], abs=1e-6)
    assert 100 * ours["overshoot"] == pytest.approx(info["Overshoot"], abs=1e-3)
    assert ours["peak"] == pytest.approx(info["Peak"], rel=1e-6)
    if zeta < 1:  # overdamped: the peak is the (float32-flat) end of the run
        assert ours["peak_time"] == pytest.approx(info["PeakTime"], abs=1e-6)


def test_online_step_metrics_of_a_closed_loop_agree_with_step_info():
    plant = TransferFunctionPlant(num=[1.0], den=[1.0, 0.8, 1.0])
    sc = step_scenario(plant, t_end=25.0)
    ctrl = gc.get_template("pid").default(nominal_values(plant, sc))
    ctrl = eqx.tree_at(lambda c: (c.kp, c.wi, c.wd), ctrl, (gain(2.0), gain(0.5), gain(2.0)))
    res = gc.simulate(plant, ctrl, sc, record=True)
    m = res.metrics
    y = np.asarray(res.trajectory["output"])
    t = np.asarray(res.trajectory["time"])
    info = ct.step_info(y, timepts=t, final_output=1.0)
    assert float(m.rise_time[0]) == pytest.approx(info["RiseTime"], abs=1e-6)
    assert float(m.settling_time[0, 0]) == pytest.approx(info["SettlingTime"], abs=1e-6)
    assert 100 * float(m.overshoot[0]) == pytest.approx(info["Overshoot"], abs=1e-3)
    offline = gc.metrics_from_trajectory(res.trajectory, sc)
    assert float(offline.rise_time[0]) == pytest.approx(float(m.rise_time[0]))


# --- frequency-domain specs in the objective -----------------------------------------------


def test_phase_margin_spec_drives_the_tuning(key):
    plant = TransferFunctionPlant(num=[2.0], den=[1.0, 3.0, 2.0], delay=0.1)
    spec = gc.Spec(overshoot=0.3, phase_margin=65.0, gain_margin=8.0, max_pole_real=-0.05)
    _, sc, objective = gc.tracking_case(plant, spec, t_end=15.0)
    problem = gc.Problem.build(plant, sc, objective=objective)
    template = gc.get_template("pi").default(nominal_values(plant, sc))
    # the template's default gains are stable but short of the margin limit
    ev0 = gc.evaluate(problem, template)
    assert not ev0.passed and 30.0 < ev0.spec["phase_margin"]["value"] < 65.0
    assert ev0.terms["penalty"] > 0
    res = gc.tune(problem, template, key=key, population=24, generations=12)
    ev = gc.evaluate(problem, res.controller)
    a = analyse(plant, res.controller, sc)
    assert ev.passed, ev.spec
    assert a.phase_margin > 65.0 and a.gain_margin_db > 8.0 and a.max_pole_real < -0.05


def test_spec_rejects_bad_frequency_limits():
    with pytest.raises(ValueError, match="sensitivity_peak must be > 1"):
        gc.Spec(sensitivity_peak=0.9)
    with pytest.raises(ValueError, match="phase_margin must be > 0"):
        gc.Spec(phase_margin=-5.0)
    with pytest.raises(ValueError, match="settling_time_min"):
        gc.Spec(settling_time=1.0, settling_time_min=2.0)


def test_adaptation_state_pole_is_set_aside_not_called_unstable(paper, nominal):
    """The adaptive SMC's switching-gain state multiplies sat(s / phi), which is 0 at the
    operating point: its eigenvalue z = 1 is its own (the loop does not feed it back).
    The linear analysis names it and judges the stability of the rest."""
    from gencontrol_jax.analysis import analyse, linearise, operating_point
    from gencontrol_jax.analysis.linearise import _raw_matrix

    plant, scenario, _ = paper
    ctrl = gc.get_template("adaptive_smc").default(nominal)
    a = analyse(plant, ctrl, scenario)
    assert a.stable
    assert a.set_aside and all(s.startswith("controller state") for s in a.set_aside)
    assert "integral or adaptation" in a.stability_text
    # the raw closed-loop matrix does have the marginal eigenvalue the report used to flag
    op = operating_point(plant, ctrl, scenario)
    lin = linearise(plant, ctrl, op, scenario.control_period)
    raw = np.asarray(_raw_matrix(jax.tree.map(lambda v: np.asarray(v, np.float64), lin)))
    assert np.max(np.abs(np.linalg.eigvals(raw))) == pytest.approx(1.0, abs=1e-6)
    assert float(gc.analysis.loop_figures(lin).spectral_radius) < 1.0
