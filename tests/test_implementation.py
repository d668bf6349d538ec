"""Implementation effects (ADC, sensor noise, sensor filter, PWM), each against an
independent numpy computation; the ideal loop unchanged; the [implementation] table."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gencontrol_jax as gc
from gencontrol_jax.config import PAPER_CASE, ConfigError, build_config, load_config
from gencontrol_jax.implementation import Implementation, Sensor
from gencontrol_jax.scenario import stack, uncertainty_batch
from gencontrol_jax.verdict import Check, CheckKind, Verdict, averaged_verdict

IMPLEMENTED = PAPER_CASE.parent / "paper_case_implemented.toml"


@pytest.fixture(scope="module")
def short():
    return gc.paper_case(t_end=0.3)


@pytest.fixture(scope="module")
def short_nominal(short):
    return short.nominal_values()


def _grid(lo, hi, bits):
    return lo + np.arange(2**bits) * (hi - lo) / (2**bits - 1)


def _on_grid(values, lo, hi, bits):
    step = (hi - lo) / (2**bits - 1)
    j = (np.asarray(values, float) - lo) / step
    return np.all(np.abs(j - np.round(j)) < 1e-3) and np.all((j > -1e-3) & (j < 2**bits))


def _run(plant, scenario, ctrl, impl, **kw):
    problem = gc.Problem.build(plant, scenario, implementation=impl, **kw)
    return gc.evaluate(problem, ctrl, record=True)


# --- the ideal loop is today's -------------------------------------------------------

# J, overshoot and steady-state error of the code before implementation effects existed
# (commit 78bd85f), paper case cut to 0.3 s, float32
GOLDEN = {
    ("smc", False): (10.35777473449707, 0.0008127593901008368, 0.018729912117123604),
    ("smc", True): (5.260333061218262, 0.0005421447567641735, 0.01900615729391575),
    ("cascaded_pi", False): (1.141383409500122, 0.010053024627268314, 7.564163388451561e-05),
    ("cascaded_pi", True): (1.1689505577087402, 0.010135345160961151, 7.568130240542814e-05),
}


@pytest.mark.parametrize("name,delay", list(GOLDEN))
def test_ideal_loop_gives_the_previous_numbers(short, short_nominal, name, delay):
    plant, scenario, _ = short
    ctrl = gc.get_template(name).default(short_nominal)
    ev = gc.evaluate(gc.Problem.build(plant, scenario, delay=delay), ctrl)
    j, overshoot, ess = GOLDEN[(name, delay)]
    # to 1e-4 in J (the speed issue's bound for a change that is not meant to change
    # results): the ITAE of a settled loop sums errors of a few float32 ulps, so a
    # reorganised simulator program (626d587: both state components from one loop)
    # moved cascaded_pi's J by 2.5e-5 with the output within 6e-7 everywhere
    assert ev.cost == pytest.approx(j, rel=1e-4)
    assert ev.summary()["overshoot"] == pytest.approx(overshoot, rel=1e-4, abs=1e-9)
    assert ev.summary()["steady_state_error"] == pytest.approx(ess, rel=1e-4, abs=1e-9)
    assert ev.implementation == ""
    # an implementation with no effect at all takes the effects path and changes nothing
    ev0 = gc.evaluate(
        gc.Problem.build(plant, scenario, delay=delay, implementation=Implementation.build(plant)),
        ctrl,
    )
    assert ev0.cost == pytest.approx(ev.cost, rel=1e-6)


# --- ADC -----------------------------------------------------------------------------


def test_adc_takes_only_values_on_its_grid(short, short_nominal):
    plant, scenario, _ = short
    sensors = {
        "v_out": Sensor(bits=8, full_scale=(0.0, 150.0)),
        "i_L": Sensor(bits=6, full_scale=(0.0, 5.0)),  # clips the start-up peak
    }
    ev = _run(
        plant,
        scenario,
        gc.get_template("cascaded_pi").default(short_nominal),
        Implementation.build(plant, sensors),
    )
    traj = ev.trajectory
    true_v = traj["output"][0]
    true_i = traj["current"][0]  # the boost's current is i_L
    seen_v, seen_i = traj["sensed"]["v_out"][0], traj["sensed"]["i_L"][0]
    assert _on_grid(seen_v, 0.0, 150.0, 8) and _on_grid(seen_i, 0.0, 5.0, 6)
    # on the grid and the nearest level of the clipped true value (within half a step;
    # a value on a midpoint may round either way in float32)
    for seen, true, (lo, hi, bits) in ((seen_v, true_v, (0, 150, 8)), (seen_i, true_i, (0, 5, 6))):
        step = (hi - lo) / (2**bits - 1)
        err = np.abs(np.asarray(seen, float) - np.clip(true, lo, hi))
        assert np.all(err <= 0.5 * step + 1e-5 * (hi - lo))
    assert np.max(seen_i) == pytest.approx(5.0) and np.max(true_i) > 5.0  # clipped
    np.testing.assert_array_equal(traj["sensed"]["y"][0], seen_v)  # y is v_out's sensor
    np.testing.assert_array_equal(traj["sensed"]["v_in"][0], traj["exogenous"]["input_voltage"][0])


# --- sensor noise ----------------------------------------------------------------------


def test_noise_has_the_rms_asked_and_is_seeded(short):
    plant, scenario, _ = short
    ol = gc.get_template("open_loop").default(gc.nominal_values(plant, scenario))

    def noise(seed, rms=0.5):
        impl = Implementation.build(plant, {"v_out": Sensor(noise_rms=rms)}, seed=seed)
        traj = _run(plant, scenario, ol, impl).trajectory
        return traj["sensed"]["v_out"][0] - traj["output"][0]

    n0 = noise(0)
    assert len(n0) == scenario.n_periods == 6000
    assert np.std(n0) == pytest.approx(0.5, rel=0.05)  # 6000 draws: ~1 % standard error
    assert abs(np.mean(n0)) < 4 * 0.5 / np.sqrt(len(n0))
    assert abs(np.corrcoef(n0[:-1], n0[1:])[0, 1]) < 0.05  # white
    np.testing.assert_array_equal(noise(0), n0)  # reproducible
    n1 = noise(1)
    assert not np.allclose(n1, n0) and abs(np.corrcoef(n0, n1)[0, 1]) < 0.05


def test_noise_is_common_to_a_swarm_and_differs_between_members(short, short_nominal):
    plant, scenario, _ = short
    # noise alone: with an ADC or PWM in the loop a float32 rounding difference between
    # a swarm's and a lone evaluation can flip a quantisation level (J differs ~1e-4)
    impl = Implementation.build(plant, {"v_out": Sensor(noise_rms=0.5)})
    tmpl = gc.get_template("cascaded_pi").default(short_nominal)
    other = jax.tree.map(lambda a: a * 1.3 if eqx_inexact(a) else a, tmpl)
    swarm = stack([tmpl, other, tmpl])
    # two identical members: only their noise differs
    plants, scenarios = stack([plant, plant]), stack([scenario, scenario])
    problem = gc.Problem.build(plants, scenarios, implementation=impl)
    j = np.asarray(problem.member_swarm_costs(swarm))  # (member, particle)
    assert j[0, 0] == j[0, 2] and j[1, 0] == j[1, 2]  # same noise for every particle
    assert j[0, 0] != j[1, 0]  # a different draw per member
    alone = np.asarray(problem.costs(tmpl)[0])  # the particle scored alone: same noise
    np.testing.assert_allclose(j[:, 0], alone, rtol=1e-5)
    # every particle of a member gets that member's key (a swarm runs members x particles
    # as one lane axis; a lane order that gave particle 1 the other member's key fails)
    np.testing.assert_allclose(j[:, 1], np.asarray(problem.costs(other)[0]), rtol=1e-5)
    # the nominal problem is the batch's member 0 (same noise), as the design loop assumes
    nominal = gc.Problem.build(plant, scenario, implementation=impl)
    assert problem.leads(nominal)
    assert gc.evaluate(nominal, tmpl).cost == pytest.approx(float(alone[0]), rel=1e-5)


def eqx_inexact(a):
    return isinstance(a, jax.Array) and jnp.issubdtype(a.dtype, jnp.floating)


# --- PWM -----------------------------------------------------------------------------


def test_pwm_quantises_the_applied_input(short, short_nominal):
    plant, scenario, _ = short
    impl = Implementation.build(plant, pwm_bits=7)
    traj = _run(
        plant, scenario, gc.get_template("cascaded_pi").default(short_nominal), impl, delay=True
    ).trajectory
    lo, hi = (float(b) for b in plant.input_bounds())
    u, cmd = traj["input"][0], traj["command"][0]
    assert _on_grid(u, lo, hi, 7)
    g = _grid(lo, hi, 7)
    expected = g[np.argmin(np.abs(np.clip(cmd, lo, hi)[:, None] - g[None, :]), axis=1)]
    np.testing.assert_allclose(u[1:], expected[:-1], atol=1e-6)  # one period late
    assert len(np.unique(np.round(u, 6))) > 5


# --- sensor filter -------------------------------------------------------------------


def test_filter_step_response_is_the_analytic_first_order_one():
    dt, tau = 1e-4, 7e-4
    impl = Implementation(
        sensors={"v": Sensor(filter_tau=jnp.asarray(tau))},
        pwm_bits=None,
        key=jnp.zeros(2, jnp.uint32),
    )
    state = {"v": (jnp.asarray(0.0), jnp.asarray(1.0))}  # rest at 0; a unit step at t = 0
    out = []
    for k in range(1, 40):
        seen, state = impl.sense({"v": jnp.asarray(1.0)}, state, k, dt)
        out.append(float(seen["v"]))
    t = dt * np.arange(1, 40)
    np.testing.assert_allclose(out, 1.0 - np.exp(-t / tau), atol=1e-6)


def test_filter_in_the_loop_matches_a_numpy_filter(short, short_nominal):
    plant, scenario, _ = short
    tau = 2e-4
    impl = Implementation.build(plant, {"v_out": Sensor(filter_tau=tau)})
    traj = _run(
        plant, scenario, gc.get_template("cascaded_pi").default(short_nominal), impl
    ).trajectory
    v, seen = np.asarray(traj["output"][0], float), np.asarray(traj["sensed"]["v_out"][0])
    # first-order low-pass of the samples joined linearly (first-order hold), numpy
    dt = scenario.control_period
    e = np.exp(-dt / tau)
    y = np.empty_like(v)
    y[0] = v[0]
    for k in range(1, len(v)):
        y[k] = e * y[k - 1] + (1 - e) * v[k - 1] + (1 - tau / dt * (1 - e)) * (v[k] - v[k - 1])
    np.testing.assert_allclose(seen, y, atol=1e-3)
    assert np.max(np.abs(seen - v)) > 0.1  # it does lag the start-up


# --- verdict ---------------------------------------------------------------------------


def test_the_verdict_says_which_loop_it_judged(short, short_nominal):
    plant, scenario, _ = short
    cfg = load_config(IMPLEMENTED)
    ctrl = gc.get_template("cascaded_pi").default(short_nominal)
    ev = gc.evaluate(gc.Problem.build(plant, scenario, implementation=cfg.implementation), ctrl)
    assert ev.implementation.startswith("12-bit ADC on v_out, i_L, v_in")
    v = averaged_verdict(ev, None)
    assert v.loop.startswith("as implemented: 12-bit ADC") and "10-bit PWM" in v.text()
    assert "as implemented (12-bit ADC" in v.text()
    assert Verdict.from_dict(v.to_dict()) == v
    done = v.with_checks([Check(CheckKind.REFERENCE_SOLVER, True)])
    assert done.implementation == v.implementation
    assert averaged_verdict(gc.evaluate(gc.Problem.build(plant, scenario), ctrl), None).loop == (
        "ideal loop"
    )


# --- config ----------------------------------------------------------------------------


def test_the_shipped_implemented_config():
    cfg = load_config(IMPLEMENTED)
    impl = cfg.implementation
    assert impl.pwm_bits == 10 and impl.output_source == "v_out"
    assert set(impl.sensors) == {"v_out", "i_L", "v_in"}
    assert all(s.bits == 12 for s in impl.sensors.values())
    assert float(impl.sensors["v_out"].noise_rms) == pytest.approx(0.002 * 150.0)
    assert float(impl.sensors["v_in"].noise_rms) == pytest.approx(0.002 * 100.0)
    assert impl.sensors["i_L"].noise_rms is None
    assert load_config(PAPER_CASE).implementation is None


def _raw(table):
    return {"implementation": table}


@pytest.mark.parametrize(
    "table,message",
    [
        ({"pwm_bit": 10}, "unknown key implementation.pwm_bit; allowed"),
        ({"pwm_bits": 0}, "implementation.pwm_bits must be in [1, 32]"),
        ({"pwm_bits": 9.5}, "implementation.pwm_bits must be int"),
        ({"sensors": {"v_o": {"bits": 12}}}, "implementation.sensors.v_o: the plant"),
        ({"sensors": {"v_out": {"bit": 12}}}, "unknown key implementation.sensors.v_out.bit"),
        (
            {"sensors": {"v_out": {"bits": 12}}},
            "implementation.sensors.v_out.full_scale is required",
        ),
        (
            {"sensors": {"v_out": {"bits": 12, "full_scale": [150, 0]}}},
            "implementation.sensors.v_out.full_scale must be [lo, hi]",
        ),
        ({"sensors": {"v_out": {"noise_rms": "0.2"}}}, "implementation.sensors.v_out.noise_rms"),
        ({"sensors": {"v_out": {"noise_rms": "0.2 %"}}}, "needs implementation.sensors.v_out"),
        ({"sensors": {"v_out": {"noise_rms": -1.0}}}, "noise_rms must be >= 0"),
        ({"sensors": {"v_out": {"filter_tau": 0}}}, "filter_tau must be > 0 s"),
    ],
)
def test_bad_implementation_tables_name_the_key(table, message):
    with pytest.raises(ConfigError) as e:
        build_config(_raw(table))
    assert message in str(e.value) and "\n" not in str(e.value)


def test_an_unknown_measurement_lists_the_plants_measurements():
    with pytest.raises(ConfigError, match=r"its measurements are \['v_out', 'i_L', 'v_in'\]"):
        build_config(_raw({"sensors": {"v_o": {"bits": 12, "full_scale": [0, 1]}}}))


def test_pwm_needs_finite_input_bounds():
    raw = {"plant": {"type": "tf", "num": [1.0], "den": [1.0, 1.0], "input_limits": "none"}}
    with pytest.raises(ConfigError, match=r"implementation\.pwm_bits needs finite input bounds"):
        build_config({**raw, **_raw({"pwm_bits": 10})})
    cfg = build_config({**raw, **_raw({"sensors": {"y": {"bits": 10, "full_scale": [-2, 2]}}})})
    assert cfg.implementation.output_source == "y"


# --- tuning with the effects on ----------------------------------------------------------


def test_a_short_tune_runs_with_the_effects_on(short, short_nominal):
    plant, scenario, _ = short
    cfg = load_config(IMPLEMENTED)
    plants, scenarios = uncertainty_batch(plant, scenario, {"inductance": 0.3})
    problem = gc.Problem.build(plants, scenarios, implementation=cfg.implementation)
    tmpl = gc.get_template("cascaded_pi").default(short_nominal)
    res = gc.tune(problem, tmpl, key=jax.random.key(0), population=8, generations=3)
    ev = gc.evaluate(problem, res.controller)
    # quantisation makes J discontinuous in the state: the swarm's float32 evaluation and
    # this lone one may round one level differently somewhere (~1e-4 of J)
    assert np.isfinite(res.cost) and ev.cost == pytest.approx(res.cost, rel=2e-3)
    assert ev.cost <= gc.evaluate(problem, tmpl).cost + 1e-6
    # the effects cost something: the same gains on the ideal loop score differently
    assert gc.evaluate(problem.ideal, res.controller).cost != ev.cost


# --- the design loop and its report ----------------------------------------------------


@pytest.mark.slow
def test_a_design_with_the_effects_on_is_judged_and_reported_as_implemented(short, tmp_path):
    from gencontrol_jax.report import build_report
    from gencontrol_jax.search import DesignSettings, RunStore, design

    plant, scenario, _ = short
    impl = load_config(IMPLEMENTED).implementation
    result = design(
        plant,
        scenario,
        run_dir=tmp_path / "run",
        implementation=impl,
        settings=DesignSettings(
            start="cascaded_pi",
            population=8,
            generations=2,
            max_attempts=1,
            verify=False,
            baselines=(),
        ),
    )
    verdict = result.best.diagnosis.verdict
    assert verdict.implementation == impl.describe()
    assert "as implemented (12-bit ADC" in verdict.text()
    # the effects travel with the pickled problems
    assert RunStore(tmp_path / "run").problem()["nominal"].implementation.pwm_bits == 10
    md = build_report(tmp_path / "run")["markdown"].read_text()
    assert "## Ideal loop and as implemented (final controller)" in md
    assert "| as implemented | nominal |" in md and "| ideal loop | nominal |" in md
    assert "as implemented (12-bit ADC" in md
    # the README's comparison script, on this run as both designs
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "benchmarks" / "implementation.py"
    spec = importlib.util.spec_from_file_location("bench_implementation", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    rows = bench.run(tmp_path / "run", tmp_path / "run", seeds=(0, 1))
    assert [r["loop"] for r in rows[:3]] == [
        "ideal loop",
        "as implemented (seed 0)",
        "as implemented (seed 1)",
    ]
    seed0 = rows[1]["nominal"]["J"]
    assert seed0 == pytest.approx(result.best.cost, rel=2e-3)  # the run's own loop
    assert rows[2]["nominal"]["J"] != seed0  # another noise draw
    assert "| implemented (CascadedPI) | ideal loop |" in bench._table(rows)


def test_new_noise_levels_ranges_and_seeds_do_not_retrace(short, short_nominal):
    """Noise RMS, full-scale ranges, filter constants and the key are arrays: another
    value reuses the compiled swarm cost; other bits (static) are a new program."""
    from gencontrol_jax.tuning import pso as pso_mod

    plant, scenario, _ = short
    tmpl = gc.get_template("cascaded_pi").default(short_nominal)
    kw = dict(key=jax.random.key(0), population=8, generations=2, chunk=2)

    def impl(rms, top, seed, bits=12):
        sensors = {"v_out": Sensor(bits=bits, full_scale=(0.0, top), noise_rms=rms)}
        return Implementation.build(plant, sensors, pwm_bits=10, seed=seed)

    def tuned(i):
        return gc.tune(gc.Problem.build(plant, scenario, implementation=i), tmpl, **kw).cost

    first = tuned(impl(0.3, 150.0, 0))
    traces = pso_mod.TRACE_COUNTS["swarm_cost"]
    second = tuned(impl(0.6, 160.0, 5))
    assert pso_mod.TRACE_COUNTS["swarm_cost"] == traces and second != first
    tuned(impl(0.3, 150.0, 0, bits=10))
    assert pso_mod.TRACE_COUNTS["swarm_cost"] > traces
