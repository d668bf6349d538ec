"""Closed-loop simulation: ``lax.scan`` over control periods.

Per period ``k``: sample ``meas = plant.measure(x, w)``, run the controller once,
sanitise its command (non-finite -> the rest input, 0 clipped to the bounds) and
saturate it to the plant's input bounds, hold it (ZOH; with ``delay=True`` the
command computed at ``k`` is applied in period ``k + 1``, a one-period computation
delay; a plant's dead time adds whole periods from a buffer and a fractional part
split inside the period, see :func:`delay_split`), and advance the plant through
the period's segments with the integrator. Metrics accumulate
online in the scan carry; the trajectory is stored only when ``record=True``.

With an :class:`~gencontrol_jax.implementation.Implementation` the controller sees the
sensed measurements (noise, filter, ADC; the filters' state rides in the carry) and the
plant gets the PWM-quantised input; the metrics are always of the true output.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .controllers import AbstractController
from .implementation import Implementation
from .integrators import RK4, AbstractIntegrator
from .metrics import Metrics, MetricsConfig, MetricState, SegmentTable, held, relative_error
from .plants import AbstractPlant
from .scenario import InitialCondition, Scenario


class SimResult(eqx.Module):
    metrics: Metrics
    final_state: jax.Array
    trajectory: dict | None = None
    final_controller_state: object = None
    final_input: jax.Array | None = None


def advance(plant: AbstractPlant, integrator: AbstractIntegrator, x, u, w, dt):
    """Advance the plant state by one control period with held input ``u``."""
    return advance_checked(plant, integrator, x, u, w, dt)[0]


def advance_checked(plant: AbstractPlant, integrator: AbstractIntegrator, x, u, w, dt):
    """:func:`advance`, also returning whether every integrator call succeeded."""
    x, ok = _integrate_period(plant, integrator, x, u, w, dt)
    return _finish_period(plant, x, u), ok


def _integrate_period(plant, integrator, x, u, w, dt):
    """The period's segments, all but the last one's projection and the latch
    (:func:`_finish_period`): the integrator's own result, for the packed carry."""
    ok = jnp.asarray(True)
    for i, (h, v) in enumerate(plant.segments(u, dt)):
        if i:
            x = plant.project(x)
        x, ok_seg = plant.integrate_segment(integrator, x, v, h, w)
        ok = ok & ok_seg
    return x, ok


def _finish_period(plant, x, u):
    return plant.latch(plant.project(x), u)


def delay_split(plant: AbstractPlant, dt: float, computation_delay: bool) -> tuple[int, float]:
    """Total input delay as ``(m, f)``: ``m`` whole control periods and a fraction ``f``.

    During period ``k`` the plant sees ``u[k-m-1]`` for the first ``f dt`` and
    ``u[k-m]`` for the rest (``f = 0``: ``u[k-m]`` throughout). The plant's dead
    time and the optional one-period computation delay add up.
    """
    periods = plant.input_delay() / dt + (1.0 if computation_delay else 0.0)
    m = int(np.floor(periods + 1e-9))
    f = periods - m
    return (m, 0.0) if f < 1e-9 else (m, float(f))


def initial_state(plant: AbstractPlant, scenario: Scenario) -> jax.Array:
    """The plant state at t = 0 (see :class:`~gencontrol_jax.scenario.InitialCondition`)."""
    if scenario.initial_state is not None:
        return scenario.initial_state
    r0, w0 = scenario.signals(0)
    if scenario.initial is InitialCondition.STEADY_STATE:
        return plant.equilibrium(r0, w0, scenario.control_period)[0]
    return plant.rest_state(w0)


def rollout(
    plant: AbstractPlant,
    controller: AbstractController,
    scenario: Scenario,
    *,
    integrator: AbstractIntegrator = RK4(),
    delay: bool = False,
    record: bool = False,
    config: MetricsConfig = MetricsConfig(),
    implementation: Implementation | None = None,
    zeros: tuple[str, ...] = (),
) -> SimResult:
    """The un-jitted simulation (``vmap`` it; :func:`simulate` is the jitted driver).

    One ``lax.scan`` over every control period; the segment each period belongs to
    comes in with the scanned inputs, and the metrics of the segment in progress are
    scalars in the carry (:class:`~gencontrol_jax.metrics.MetricState`).
    ``implementation``: the sensor chains and PWM resolution (``None``: the ideal loop);
    its ``key`` is this run's noise key (see :meth:`Implementation.for_member`).
    ``zeros``: the plant's parameters that are exactly 0 (:meth:`AbstractPlant.exact_zeros`,
    computed on the host where the plant is concrete): the model leaves their terms out.
    """
    plant = plant.fold_zeros(zeros)
    impl = implementation
    dt = scenario.control_period
    table = SegmentTable.from_scenario(scenario, config)
    lo, hi = plant.input_bounds()
    f = jnp.result_type(float)
    r0, w0 = scenario.signals(0)
    x0 = initial_state(plant, scenario)
    n_x = x0.shape[-1]

    def body(carry, step):
        # The state travels as separate components (see RK4): stacking them here and
        # splitting below is folded away by XLA, leaving particle-contiguous arrays.
        x_good, raw, u_step, cstate, past, acc, sstate = carry
        k, tau = step[0], step[2]
        # the last period's step, finished and checked now (period 0 has none behind it)
        x_parts, stepped_finite, acc = _settle(plant, x_good, raw, u_step, acc, k == 0, tau)
        x = jnp.stack(x_parts)
        r, w = scenario.signals(k)
        meas = plant.measure(x, w)
        sensed = meas
        if impl is not None:
            sensed, sstate = impl.sense(meas, sstate, k, dt)
        u_cmd, cstate = controller(sensed, r, cstate, dt)
        u_cmd = jnp.reshape(jnp.asarray(u_cmd, f), ())
        u_cmd = jnp.where(jnp.isfinite(u_cmd), u_cmd, u_rest)
        u_new = jnp.clip(u_cmd, lo, hi)
        if impl is not None:
            u_new = impl.apply(u_new, lo, hi)
        # past = (u[k-1], ..., u[k-n_past]); the plant sees u[k-m] (and u[k-m-1] first)
        hist = (u_new, *past)
        u = hist[m]
        y = meas["y"]
        rel, absrel, finite = relative_error(y, r, config)
        acc = acc.update(step, y, r, rel, absrel, dt, config)
        current = plant.current(x)
        run = acc.run.update(k, absrel, finite, tau, u, u_cmd, current, (lo, hi), dt, config)
        # the held input and signals computed once: without the barrier XLA fuses the
        # controller into each Runge-Kutta stage and computes it there again
        u_held, w_held = jax.lax.optimization_barrier((u, w))
        if frac:
            x_mid, ok1 = advance_checked(plant, integrator, x, hist[m + 1], w_held, frac * dt)
            rest = (1.0 - frac) * dt
            x_next, ok2 = _integrate_period(plant, integrator, x_mid, u_held, w_held, rest)
            solver_ok = ok1 & ok2
        else:
            x_next, solver_ok = _integrate_period(plant, integrator, x, u_held, w_held, dt)
        run = run.after_step(jnp.asarray(True), solver_ok)
        acc = eqx.tree_at(lambda a: a.run, acc, run)
        out = None
        if record:
            out = {
                "state": x,
                "output": y,
                "reference": r,
                "input": u,
                "command": u_cmd,
                "current": current,
                "exogenous": w,
                "state_finite": stepped_finite,  # this period's state, before the freeze
            }
            if impl is not None:  # what the controller saw
                out["sensed"] = {n: jnp.asarray(v, f) for n, v in sensed.items()}
        raw = _pack([x_next[i] for i in range(n_x)])
        carry = (tuple(x_parts), raw, u, cstate, hist[:n_keep], acc, sstate)
        return carry, out

    m, frac = delay_split(plant, dt, delay)
    n_past = m + (1 if frac else 0)
    n_keep = max(n_past, 1)  # the last command is kept too (the operating point's input)
    # before t = 0 the plant saw its rest input (0, or the nearest limit)
    u_rest = jnp.clip(jnp.zeros((), f), lo, hi)
    meas0 = plant.measure(x0, w0)
    carry = (
        tuple(x0[i] for i in range(n_x)),
        _pack([x0[i] for i in range(n_x)]),
        u_rest,
        controller.init_state(meas0, r0),
        tuple(u_rest for _ in range(n_keep)),
        MetricState.init(table, meas0["y"], r0, config),
        impl.init_state(meas0) if impl is not None else {},
    )
    carry = batched_like(carry, (controller, plant, scenario, impl))
    xs = (
        jnp.asarray(table.k, jnp.int32),
        jnp.asarray(table.seg, jnp.int32),
        jnp.asarray(table.tau, f),
        jnp.asarray(table.in_window),
        jnp.asarray(table.first),
        jnp.asarray(table.last),
        jnp.asarray(table.is_reference_change[table.seg]),
    )
    carry, traj = jax.lax.scan(body, carry, xs)
    x_good, raw, u_step, cstate, past, acc, _ = carry
    x_end, stepped_finite, acc = _settle(plant, x_good, raw, u_step, acc, False, 0.0)
    x_end = jnp.stack(x_end)
    metrics = acc.finalize(table, config, dt)
    if record:
        # period k's step is checked at the start of period k + 1 (the last one here)
        finite = traj.pop("state_finite")
        traj["next_state_finite"] = jnp.concatenate([finite[1:], stepped_finite[None]])
        traj["time"] = jnp.asarray(table.k * dt, f)
        traj["input_bounds"] = (lo, hi)
    return SimResult(
        metrics=metrics,
        final_state=x_end,
        trajectory=traj if record else None,
        final_controller_state=cstate,
        final_input=past[0],
    )


def _pack(parts):
    """The state's components in pairs as complex numbers (an odd last one as it is).

    The integrator's result leaves a period only through this carry: XLA then computes
    both components of a pair in one loop, from one evaluation of the Runge-Kutta
    stages (stacked, the state was written by one loop per component, each computing
    the whole step). Packing and unpacking change no bit."""
    out = [jax.lax.complex(parts[i], parts[i + 1]) for i in range(0, len(parts) - 1, 2)]
    if len(parts) % 2:
        out.append(parts[-1])
    return tuple(out)


def _unpack(packed) -> list:
    parts = []
    for p in packed:
        if jnp.iscomplexobj(p):
            parts += [jnp.real(p), jnp.imag(p)]
        else:
            parts.append(p)
    return parts


def _settle(plant, x_good, raw, u_step, acc: MetricState, start, tau):
    """A period's step as the next period sees it: ``raw`` (packed, see :func:`_pack`)
    projected and latched with the input ``u_step`` it was held at; a non-finite result,
    or a run that has diverged, keeps ``x_good``, the state the step started from
    (through :func:`~gencontrol_jax.metrics.held` with the period's time in its
    segment ``tau``, 0.0 after the scan: a blend, not a masked store into the carry).
    ``start`` (period 0: no step behind it) keeps ``x_good`` unchecked. Returns the
    state's components, whether the step's result was finite, and the accumulators
    with that folded in."""
    stepped = _finish_period(plant, jnp.stack(_unpack(raw)), u_step)
    stepped = [jnp.where(start, a, stepped[i]) for i, a in enumerate(x_good)]
    finite = functools.reduce(jnp.logical_and, [jnp.isfinite(c) for c in stepped]) | start
    acc = eqx.tree_at(lambda a: a.run, acc, acc.run.after_step(finite, True))
    kept = [held(a, tau) for a in x_good]
    return [jnp.where(acc.run.diverged, a, b) for a, b in zip(kept, stepped)], finite, acc


def batched_like(carry, inputs):
    """``carry`` unchanged in value, but batched under ``vmap`` whenever any of
    ``inputs`` is: ``select(p, a, a)`` with ``p`` a scalar test of one floating leaf of
    each input (``p`` is false unless that leaf is NaN; either way the result is ``a``,
    bit for bit). ``vmap`` of a ``lax.scan`` re-batches the loop body
    until the carry's batching stops changing; an initial carry that does not depend on
    the vmapped inputs (the plant state under the particle axis, the metric
    accumulators, the past inputs) cost a second pass per vmap level. Starting batched,
    the swarm program batches the body 4 times instead of 11."""
    probes = []
    for tree in inputs:
        leaves = [x for x in jax.tree.leaves(tree) if eqx.is_inexact_array(x) and x.size]
        if leaves:
            v = jnp.ravel(leaves[0])[0]
            probes.append(v != v)
    if not probes:
        return carry
    p = functools.reduce(jnp.logical_or, probes)

    def keep(a):
        if not isinstance(a, jax.Array) or not (
            jnp.issubdtype(a.dtype, jnp.number) or a.dtype == jnp.bool_
        ):
            return a  # PRNG keys and anything else: as they are
        return jax.lax.select(jnp.broadcast_to(p, a.shape), a, a)

    return jax.tree.map(keep, carry)


#: how many times each jitted simulation entry point was traced (tests count retraces)
TRACE_COUNTS = {"single": 0, "batch": 0}


@eqx.filter_jit
def _rollout_single(plant, controller, scenario, implementation, kwargs):
    TRACE_COUNTS["single"] += 1
    return rollout(plant, controller, scenario, implementation=implementation, **kwargs)


@eqx.filter_jit
def _rollout_batch(plant, controller, scenario, implementation, kwargs):
    """Every member of a batch in one vmapped call; module level, so a second call with the
    same shapes and static settings reuses the compiled program."""
    TRACE_COUNTS["batch"] += 1
    n = scenario.reference.values.shape[0]

    def member(p, s, i):
        m = implementation.for_member(i) if implementation is not None else None
        return rollout(p, controller, s, implementation=m, **kwargs)

    return jax.vmap(member)(plant, scenario, jnp.arange(n))


def simulate(
    plant: AbstractPlant,
    controller: AbstractController,
    scenario: Scenario,
    *,
    integrator: AbstractIntegrator = RK4(),
    delay: bool = False,
    record: bool = False,
    config: MetricsConfig = MetricsConfig(),
    implementation: Implementation | None = None,
) -> SimResult:
    """Simulate one closed loop (jitted). Batched plants/scenarios are vmapped.

    **Arguments:**

    - ``plant``, ``controller``, ``scenario``: the loop. If the plant and scenario
      carry a leading batch axis (from :func:`gencontrol_jax.scenario.uncertainty_batch`)
      every member is simulated in one vmapped call and every output has that axis.
    - ``integrator``: ``RK4()`` (fast path) or ``Diffrax(...)`` (reference).
    - ``delay``: apply each command one control period late.
    - ``record``: also return the trajectory (sampled at period starts).
    - ``implementation``: ADC, noise, filter and PWM effects (``None``: the ideal loop);
      batch member ``i`` draws its noise from ``implementation.for_member(i)``.

    Example::

        plant, scenario, _ = paper_case()
        ctrl = get_template("smc_boundary_layer").default(nominal_values(plant, scenario))
        res = simulate(plant, ctrl, scenario, record=True)
        res.metrics.summary()["overshoot"]
    """
    _check(plant, controller, scenario)
    kwargs = dict(integrator=integrator, delay=delay, record=record, config=config)
    kwargs["zeros"] = plant.exact_zeros()
    impl = implementation
    if _is_batched(plant, scenario):
        return _rollout_batch(plant, controller, scenario, impl, kwargs)
    m = impl.for_member(0) if impl is not None else None
    return _rollout_single(plant, controller, scenario, m, kwargs)


def _is_batched(plant, scenario) -> bool:
    return scenario.reference.values.ndim == 2


def _check(plant, controller, scenario) -> None:
    if not isinstance(plant, AbstractPlant):
        raise TypeError(f"simulate: plant must be an AbstractPlant, got {type(plant).__name__}")
    if not isinstance(controller, AbstractController):
        raise TypeError(
            f"simulate: controller must be an AbstractController, got {type(controller).__name__}"
        )
    if not isinstance(scenario, Scenario):
        raise TypeError(f"simulate: scenario must be a Scenario, got {type(scenario).__name__}")


def open_loop_waveform(
    plant: AbstractPlant, u: float, w: dict, x0, *, period: float, n_periods: int, points: int = 50
):
    """Fine-grained open-loop waveform at a fixed input (for ripple / PWM checks).

    Every segment of every period is integrated with ``points`` RK4 steps and every
    step is returned. Returns ``(t, x)`` as numpy arrays.
    """
    f = jnp.result_type(float)
    w = {k: jnp.asarray(v, f) for k, v in w.items()}
    u = jnp.asarray(u, f)

    @jax.jit
    def run(x0):
        def one_period(x, _):
            ts, xs = [], []
            t = jnp.zeros((), f)
            for h, v in plant.segments(u, period):
                dt = h / points
                for _ in range(points):
                    x = RK4().integrate(lambda s, v=v: plant.derivative(s, v, w), x, dt)
                    x = plant.project(x)
                    t = t + dt
                    ts.append(t)
                    xs.append(x)
            return x, (jnp.stack(ts), jnp.stack(xs))

        _, (ts, xs) = jax.lax.scan(one_period, x0, None, length=n_periods)
        return ts, xs

    ts, xs = run(jnp.asarray(x0, f))
    ts = np.asarray(ts) + (np.arange(n_periods) * period)[:, None]
    return ts.reshape(-1), np.asarray(xs).reshape(-1, np.asarray(x0).shape[-1])
