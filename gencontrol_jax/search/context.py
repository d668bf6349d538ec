"""What a policy knows about the case (:func:`context_of`), a run folder's finished
history (:func:`history_of`) and the prompts a model would get next (:func:`next_prompts`)."""

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..controllers import templates_for
from ..objective import Objective
from ..scenario import InitialCondition, nominal_values
from ..tuning import Problem
from .history import History
from .llm import LLMPolicy
from .policies import DesignContext
from .store import RunStore


def batch_description(batch_problem: Problem | None) -> str:
    """Which nominal values vary over the uncertainty batch and over what ranges."""
    if batch_problem is None or batch_problem.batch_size <= 1:
        return "none (the nominal plant only)"
    members = [nominal_values(*batch_problem.member(i)) for i in range(batch_problem.batch_size)]
    rows = []
    for k, v0 in members[0].items():
        if not isinstance(v0, float):
            continue
        vals = np.array([m[k] for m in members], float)
        if np.ptp(vals) > 1e-9 * max(abs(v0), 1e-30):
            rows.append(f"{k} {vals.min():.4g} .. {vals.max():.4g} (nominal {v0:.4g})")
    return (
        f"{len(members)} members (member 0 the nominal plant), every one simulated for every "
        "candidate; J aggregates them and every limit must hold on each: " + "; ".join(rows)
    )


def context_of(
    nominal_problem: Problem,
    nominal: dict,
    objective: Objective,
    batch_problem: Problem | None = None,
) -> DesignContext:
    plant, scenario = nominal_problem.member(0)
    from ..simulation import initial_state

    r0, w0 = scenario.signals(0)
    x0 = np.asarray(initial_state(plant, scenario))
    meas = plant.measure(jnp.asarray(x0), w0)
    physics = plant.physics()
    units = [u for u, _ in physics.states.values()]
    names = list(physics.states) or list(plant.state_names)
    initial = ", ".join(
        f"{n} = {float(v):.4g}{(' ' + u) if u else ''}"
        for n, v, u in zip(names, x0, units + [""] * len(x0), strict=False)
    ) + (
        " (the steady state at the first reference)"
        if scenario.initial is InitialCondition.STEADY_STATE
        else " (rest: the plant before the controller starts)"
    )
    steps = ", ".join(
        f"{name} "
        + " -> ".join(f"{float(v):g}" for v in np.atleast_1d(s.values))
        + f" at t = {', '.join(f'{k * scenario.control_period:g}' for k in s.steps)} s"
        for name, s in scenario.exogenous.items()
    )
    spec = objective.spec
    ops = spec.operations_per_step
    spec_text = "; ".join(
        [spec.describe(r.key) for r in spec.limits()]
        + ([f"fewer than {ops} operations per control step in the law"] if ops else [])
    ) + (
        "; robust over the uncertainty batch; verified on every finalist check (switched "
        "model, reference solver); J = sum of weighted terms, each limited quantity as "
        "value / limit (1.0 at its bound), plus settling, ITAE, chattering and a penalty "
        "on every violated limit (lower is better)"
    )
    return DesignContext(
        plant_description=plant.describe(),
        plant_class=type(plant).__name__,
        plant_type=type(plant),
        measurements=tuple(k for k in meas if k != "y") or ("y",),
        input_name=plant.input_name,
        input_bounds=tuple(float(b) for b in plant.input_bounds()),
        control_period=scenario.control_period,
        scenario_description=f"{scenario.t_end:g} s, reference {float(r0):g}; {steps}",
        nominal=nominal,
        spec_text=spec_text,
        templates=templates_for(plant),
        physics=physics.text(),
        initial=initial,
        batch=batch_description(batch_problem),
    )


def history_of(store: RunStore) -> History:
    """The attempts of a run folder's finished rounds (with their finalist checks)."""
    done = {e["round"] for e in store.events("round_done")}
    return History([a for a in store.attempts() if a.round in done])


def next_prompts(run_dir: Path | str) -> list[dict]:
    """The messages a language model would get next in the run at ``run_dir`` (its
    system prompt and the propose, modify or repair prompt its history calls for):
    what a model sees, inspectable without one."""
    store = RunStore(run_dir)
    probs = store.problem()
    ctx = context_of(
        probs["nominal"], store.config["nominal"], probs["nominal"].objective, probs["batch"]
    )
    settings = store.config.get("policy_settings", {})
    policy = LLMPolicy(  # builds text, never calls
        "openai/inspection-only",
        api_key="none",
        **{k: settings[k] for k in ("pool_size", "explore_after") if k in settings},
    )
    history = history_of(store)
    kind, target = policy.plan(history)[0]  # the run's first request of its next round
    arg = {"repair": {"repair": target}, "propose": {"fresh": True}}.get(kind, {"parent": target})
    return [
        {"role": "system", "content": policy.system_prompt(ctx)},
        {"role": "user", "content": policy.user_prompt(history, ctx, **arg)},
    ]
