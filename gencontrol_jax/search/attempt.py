"""One candidate, start to finish: load, check, tune, evaluate, diagnose, verify.

:func:`run_attempt` is a pure function of its job (candidate source, problems, budgets,
the PRNG seed, the parent's gains, whether it may become a finalist) and returns plain
data (numbers, strings, lists and the tuned gains as serialised bytes): what crosses
the worker boundary back to the design process. It runs only inside a worker process
(:mod:`gencontrol_jax.search.worker`); the candidate's objects never leave it.
"""

import base64
import io
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _program_cache as program_cache
from ..controllers import AbstractController, check_gains
from ..scenario import truncated
from ..simulation import initial_state, rollout
from ..tuning import evaluate_nominal_and_batch, tune
from ..tuning.pso import folded_key
from ..tuning.space import ParameterSpace
from ..verdict import Check, CheckKind, Failure, verify
from .diagnosis import diagnose
from .errors import describe_error
from .restricted import SandboxError, check_source, load_controller_class


@dataclass(frozen=True)
class AttemptJob:
    """Everything one attempt needs (host data; the problems are the run's own)."""

    source: str
    aid: int
    seed: int
    population: int
    generations: int
    swarms: int = 1
    polish_steps: int = 0
    retune_near_miss: bool = True
    parent_gains: dict = field(default_factory=dict)
    finalist_checks: tuple = ()
    best_verified_cost: float | None = None  # None: no verified design yet
    precision: str = "float32"
    agreement_tolerance: float = 0.05
    smoke_periods: int = 0  # short simulations before tuning (0: the swarm's first step)
    n_gain_sets: int = 4


class CandidateFailure(Exception):
    """A candidate that cannot go on, with the stage and a one-line reason."""

    def __init__(self, stage: str, reason: str):
        super().__init__(reason)
        self.stage, self.reason = stage, reason


def controller_bytes(controller) -> str:
    """The controller's leaves (``eqx.tree_serialise_leaves``) as base64 text."""
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, controller)
    return base64.b64encode(buf.getvalue()).decode()


@program_cache.jit
def _first_step(ctrl, plant, scenario):
    """The controller's state and first command at the scenario's start (one program:
    run eagerly, each operation of the law would be compiled on its own)."""
    r0, w0 = scenario.signals(0)
    x0 = initial_state(plant, scenario)
    meas = plant.measure(x0, w0)
    state = ctrl.init_state(meas, r0)
    u, state2 = ctrl(meas, r0, state, scenario.control_period)
    return jnp.asarray(u), state, state2


def smoke(cls, nominal: dict, plant, scenario, *, periods: int, n_gain_sets: int) -> dict:
    """Construct, one control step, short simulations at a few gain sets."""
    stage = "construct"
    try:
        if getattr(cls.default, "__isabstractmethod__", False):
            raise CandidateFailure(
                stage, f"{cls.__name__} defines no default(cls, nominal) classmethod"
            )
        ctrl = cls.default(nominal)
        if not isinstance(ctrl, AbstractController):
            raise CandidateFailure(stage, "default(nominal) did not return a controller")
        check_gains(ctrl)
        space = ParameterSpace.of(ctrl)
        stage = "first step"
        u, state, state2 = _first_step(ctrl, plant, scenario)
        if u.shape not in ((), (1,)):
            raise CandidateFailure(
                stage, f"the controller returned an input of shape {u.shape}, expected a scalar"
            )
        if jax.tree.structure(state) != jax.tree.structure(state2):
            raise CandidateFailure(
                stage,
                "the state returned by __call__ has a different structure from init_state's",
            )
        if any(a.shape != b.shape for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(state2))):
            raise CandidateFailure(stage, "the state returned by __call__ changes shape")
        if not np.isfinite(np.asarray(u)).all():
            raise CandidateFailure(
                stage,
                "the controller returns a non-finite input (NaN/inf) at the first sample "
                "with its default gains",
            )
        if periods <= 0:  # the swarm's own first generation simulates it (one compile)
            return {"controller": ctrl, "gains": list(space.names), "finite": 0}
        stage = "trace and simulate"
        short = truncated(scenario, periods)
        zs = jnp.concatenate(
            [
                space.encode(ctrl)[None],
                jax.random.uniform(jax.random.key(0), (n_gain_sets - 1, space.dim)),
            ]
        )

        @jax.jit
        def sims(zs):
            return jax.vmap(
                lambda z: rollout(plant, space.decode(z, ctrl), short, record=True).trajectory[
                    "command"
                ]
            )(zs)

        cmds = np.asarray(sims(zs))
        finite = np.isfinite(cmds).all(axis=1)
        if not finite.any():
            raise CandidateFailure(
                stage,
                "the control law produces NaN/inf inputs for every tested gain set within "
                f"{periods} periods",
            )
        return {"controller": ctrl, "gains": list(space.names), "finite": int(finite.sum())}
    except CandidateFailure:
        raise
    except SandboxError as e:
        raise CandidateFailure(stage, str(e)) from None
    except (Exception, RecursionError) as e:
        raise CandidateFailure(stage, f"{stage} failed{describe_error(e)}") from None


def _near_miss(ev, within: float = 0.25) -> bool:
    """Stable, not passing, and every failing limit within ``within`` of its value."""
    if ev.passed or not ev.spec.get("stable", {}).get("passed", False):
        return False
    for name, chk in ev.spec.items():
        if name == "stable" or chk["passed"]:
            continue
        lim, v = chk["limit"], chk["value"]
        gap = (lim - v) if chk.get("kind") == "min" else (v - lim)
        if not np.isfinite(gap) or gap / abs(lim) > within:
            return False
    return True


def _expanded_names(space: ParameterSpace, controller) -> tuple[str, ...]:
    out = []
    for n in space.names:
        size = int(np.size(getattr(controller, n)))
        out += [n] if size == 1 else [f"{n}[{i}]" for i in range(size)]
    return tuple(out)


def _seeded(template, gains: dict) -> tuple:
    """The template with a parent's gains where the names match (clipped to bounds)."""
    bounds = template.bounds()
    shared = {n: v for n, v in gains.items() if n in bounds}
    if not shared:
        return ()
    values = [
        jnp.clip(jnp.asarray(shared[n], getattr(template, n).dtype), bounds[n].low, bounds[n].high)
        for n in shared
    ]
    return (eqx.tree_at(lambda c: [getattr(c, n) for n in shared], template, values),)


def run_attempt(job: AttemptJob, problems: dict, nominal: dict, emit) -> dict:
    """Run one attempt; ``emit(type, **data)`` reports events as they happen.

    Returns ``{"ok": False, "stage", "reason", "class_name"}`` for a rejected candidate,
    or ``{"ok": True, "class_name", "cost", "gains", "unit_point", "diagnosis",
    "summary", "leaves"}``; never raises for anything the candidate does.
    """
    static = check_source(job.source)
    if not static.ok:
        return {"ok": False, "stage": static.stage, "reason": static.reason, "class_name": ""}
    programs_before = dict(program_cache.stats)
    nominal_problem, batch_problem = problems["nominal"], problems["batch"]
    tune_problem = batch_problem or nominal_problem
    plant, scenario = nominal_problem.member(0)
    try:
        try:
            cls = load_controller_class(job.source)
        except SandboxError as e:
            raise CandidateFailure("load", str(e)) from None
        except (Exception, RecursionError) as e:
            raise CandidateFailure("load", f"load failed{describe_error(e)}") from None
        try:
            fits = bool(cls.fits(plant))
        except Exception:  # a family that is not a plant class
            fits = False
        if not fits:
            family = getattr(cls, "family", None)
            names = family if isinstance(family, tuple) else (family,)
            raise CandidateFailure(
                "load",
                f"{cls.__name__} is written for "
                + " or ".join(getattr(f, "__name__", repr(f)) for f in names)
                + f" plants; the plant is a {type(plant).__name__}",
            )
        checked = smoke(
            cls, nominal, plant, scenario, periods=job.smoke_periods, n_gain_sets=job.n_gain_sets
        )
    except CandidateFailure as f:
        emit("check", id=job.aid, ok=False, stage="smoke", reason=f.reason, info=None)
        return {"ok": False, "stage": "smoke", "reason": f.reason, "class_name": static.class_name}
    emit(
        "check",
        id=job.aid,
        ok=True,
        stage="smoke",
        reason="",
        info={
            "class": cls.__name__,
            "gains": checked["gains"],
            "finite_gain_sets": checked["finite"],
        },
    )
    template = checked["controller"]
    try:
        key = folded_key(job.seed, job.aid)  # any int seed
        res = tune(
            tune_problem,
            template,
            key=key,
            seeds=_seeded(template, job.parent_gains),
            population=job.population,
            generations=job.generations,
            swarms=job.swarms,
            polish_steps=job.polish_steps,
            progress=lambda g, j: emit(
                "generation", id=job.aid, generation=g, best=j, of=job.generations
            ),
        )
        # (the swarm's own evaluation of it: no new simulation, no new program)
        ev_nom, ev_batch = evaluate_nominal_and_batch(
            nominal_problem, batch_problem, res.controller, scored=res.evaluation
        )
        extra_evals = 0
        if job.retune_near_miss and _near_miss(ev_batch or ev_nom):
            # the structure nearly meets the spec: a second, longer swarm seeded with the
            # first one's best (a new key), kept only if it is better; it runs the first
            # one's scoring and optimiser programs (any number of generations does; only
            # the small set-up programs are compiled for its step and seed counts)
            res2 = tune(
                tune_problem,
                template,
                key=folded_key(job.seed, job.aid, 1),
                seeds=(res.controller,),
                population=job.population,
                generations=2 * job.generations,
                swarms=job.swarms,
                polish_steps=job.polish_steps,
            )
            emit(
                "retuned",
                id=job.aid,
                first=res.cost,
                second=res2.cost,
                tune_s=res2.wall_time,
                first_tune_s=res.wall_time,
            )
            extra_evals = res2.evaluations  # both swarms count, whichever is kept
            if res2.cost < res.cost:
                extra_evals = res.evaluations
                res = res2
                ev_nom, ev_batch = evaluate_nominal_and_batch(
                    nominal_problem, batch_problem, res.controller, scored=res.evaluation
                )
        space = ParameterSpace.of(template)
        diag = diagnose(
            ev_nom,
            ev_batch,
            gains_unit=res.unit_point,
            gain_names=_expanded_names(space, template),
            finalist_checks=job.finalist_checks,
        )
        cost_info = _controller_cost(res.controller, nominal)
        limit = problems["nominal"].objective.spec.operations_per_step
        if limit is not None:
            diag = diag.with_cost_check(_cost_check(cost_info, limit))
        v = diag.verdict
        finalist = (
            v.pending
            and v.checks
            and all(c.passed for c in v.checks)
            and (job.best_verified_cost is None or diag.cost < job.best_verified_cost)
        )
        if finalist:
            # it passed the search's own checks and would be the best design: the
            # finalist checks decide whether it keeps that verdict
            checks = verification_checks(job, problems, res.controller, ev_nom, emit)
            diag = diag.with_checks(checks)
        leaves = controller_bytes(res.controller)
    except (Exception, RecursionError) as e:  # untrusted structure: record, go on
        return {
            "ok": False,
            "stage": "tuning",
            "reason": f"tuning failed{describe_error(e)}",
            "class_name": cls.__name__,
        }
    summary = {
        "nominal": ev_nom.summary(),
        "nominal_J": ev_nom.cost,
        "batch": ev_batch.summary() if ev_batch else None,
        "batch_J": ev_batch.cost if ev_batch else None,
        "terms": ev_batch.terms if ev_batch else ev_nom.terms,
        "nominal_terms": ev_nom.terms,
        "tune_s": res.wall_time,
        "evaluations": res.evaluations + extra_evals,
        "best_history": res.best_history.tolist(),
        "polish_gain": res.polish.gain if res.polish else None,
        "controller_cost": cost_info,
    }
    emit(
        "tuned",
        id=job.aid,
        cost=res.cost,
        gains=res.gains,
        best_history=res.best_history.tolist(),
        tune_s=res.wall_time,
        swarm_costs=list(res.swarm_costs),  # each swarm's J ([] for one swarm)
        programs={
            **program_cache.counts_since(programs_before),
            "compiled_functions": program_cache.compiled_since(programs_before),
            "loaded_functions": program_cache.loaded_since(programs_before),
            # seconds tracing, compiling and loading them (the check's, the swarms',
            # the evaluations', the finalist checks': threads' seconds, may overlap)
            "seconds": program_cache.times_since(programs_before),
            "timed": [
                {k: round(v, 4) if isinstance(v, float) else v for k, v in e.items()}
                for e in program_cache.timed_since(programs_before)
            ],
        },
    )
    return {
        "ok": True,
        "class_name": cls.__name__,
        "cost": res.cost,
        "gains": res.gains,
        "unit_point": [float(z) for z in res.unit_point],
        "diagnosis": diag.to_dict(),
        "summary": summary,
        "leaves": leaves,
    }


def _cost_check(cost: dict, limit: int) -> Check:
    """The spec's ``operations_per_step`` against the traced law's count (a law the
    count cannot trace fails, with the reason)."""
    if "ops_per_step" not in cost:
        return Check(
            CheckKind.CONTROLLER_COST,
            False,
            detail=f"operations per step unknown ({cost.get('error', 'not counted')})",
        )
    ops = int(cost["ops_per_step"])
    ok = ops < limit  # strict, like every limit of the spec (and as Failure prints it)
    failure = Failure(
        "operations_per_step", "operations per step", float(ops), float(limit), upper=True
    )
    return Check(
        CheckKind.CONTROLLER_COST,
        ok,
        cost=float(ops),
        failures=() if ok else (failure,),
        detail=f"{ops} operations per step, limit < {limit}" if ok else "",
    )


def _controller_cost(controller, nominal: dict) -> dict:
    """Operations per step and state size (:func:`~gencontrol_jax.codegen.controller_cost`),
    or ``{"error": ...}`` for a structure the count does not cover."""
    from ..codegen import controller_cost

    try:
        return controller_cost(controller, nominal).to_dict()
    except Exception as e:  # an uncovered primitive, or anything the candidate does
        return {"error": f"not counted{describe_error(e)}"}


def verification_checks(job, problems: dict, controller, ev_nom, emit) -> list:
    import time

    t0 = time.monotonic()
    checks = verify(
        problems["nominal"],
        controller,
        batch_problem=problems["batch"],
        fast_nominal=ev_nom,
        precision=job.precision,
        agreement_tolerance=job.agreement_tolerance,
    )
    emit(
        "verification",
        id=job.aid,
        checks=[c.to_dict() for c in checks],
        passed=all(c.passed for c in checks),
        seconds=time.monotonic() - t0,
    )
    return checks


def controller_from(
    source: str, nominal: dict, unit_point, gains: dict | None = None
) -> AbstractController:
    """Rebuild a tuned controller from its source and its gains (in a worker), or,
    from a spec without gains for every tuned name, from its unit-cube point."""
    cls = load_controller_class(source)
    template = cls.default(nominal)
    return rebuilt(template, unit_point, gains)


def rebuilt(template: AbstractController, unit_point, gains: dict | None) -> AbstractController:
    """``template`` with its tuned gains: ``gains`` exactly (the values the tuner
    simulated and scored; see :meth:`ParameterSpace.assign`) when they name every tuned
    gain, else decoded from ``unit_point``."""
    space = ParameterSpace.of(template)
    if gains and all(n in gains for n in space.names):
        return space.assign(template, gains)
    if len(unit_point) != space.dim:
        missing = [n for n in space.names if n not in (gains or {})]
        raise ValueError(
            f"{type(template).__name__}: no tuned gains for {', '.join(missing)} and a unit "
            f"point of {len(unit_point)} coordinates, not {space.dim}"
        )
    return space.decode(np.asarray(unit_point, dtype=float), template)
