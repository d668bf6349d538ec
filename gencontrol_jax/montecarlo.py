"""Verification at scale: a controller on thousands of seeded plant draws.

:func:`verify_draws` evaluates a controller on ``N`` Monte Carlo draws of a plant's
uncertain parameters and signals (or on a dense grid of them) and reports the worst
case, the fraction of draws that meet every limit of the spec with a one-sided
Clopper-Pearson lower confidence bound, and the parameters of the worst draws.

Draw ``i`` is a function of ``(seed, i)`` alone (``fold_in(key(seed), i)``), so the
result does not depend on how the work is split. Draws are evaluated in chunks that fit
memory, each chunk in one jitted call sharded over the process's local devices; with
``jax.distributed`` initialised, process ``p`` of ``P`` takes chunks ``p, p + P, ...``
and the per-draw results are gathered over the processes (CPU collectives on a CPU
cluster), so every process returns the same :class:`DrawVerification`.

Example::

    plant, scenario, _ = gc.paper_case()
    res = gc.verify_draws(
        gc.Problem.build(plant, scenario), controller,
        {"inductance": 0.3, "capacitance": 0.3, "input_voltage": (40, 60)}, draws=10_000)
    print(res.report())
"""

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .controllers import AbstractController
from .scenario import (
    InitialCondition,
    factor_bounds,
    members_of,
    nominal_of,
    scaled_batch,
    stack,
)
from .tuning import Problem, evaluate


@dataclass(frozen=True)
class DrawVerification:
    """Per-draw results of :func:`verify_draws` (host arrays, draw ``i`` at index ``i``)."""

    parameters: dict[str, np.ndarray]  # the drawn value of each uncertain name
    costs: np.ndarray  # J of each draw
    values: dict[str, np.ndarray]  # each spec limit's quantity per draw
    limits: dict[str, tuple[float, bool]]  # key -> (limit, upper: value must stay below)
    passed: np.ndarray  # every limit met and the loop stable
    mode: str
    processes: int
    devices: int
    wall_s: float

    def to_dict(self) -> dict:
        """Plain numbers (what a worker sends back)."""
        return {
            "parameters": {k: v.tolist() for k, v in self.parameters.items()},
            "costs": self.costs.tolist(),
            "values": {k: v.tolist() for k, v in self.values.items()},
            "limits": {k: [float(lim), bool(up)] for k, (lim, up) in self.limits.items()},
            "passed": self.passed.tolist(),
            "mode": self.mode,
            "processes": self.processes,
            "devices": self.devices,
            "wall_s": self.wall_s,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "DrawVerification":
        def arr(v, dtype=float):
            return np.asarray(v, dtype)

        return cls(
            parameters={str(k): arr(v) for k, v in d["parameters"].items()},
            costs=arr(d["costs"]),
            values={str(k): arr(v) for k, v in d["values"].items()},
            limits={str(k): (float(lim), bool(up)) for k, (lim, up) in d["limits"].items()},
            passed=arr(d["passed"], bool),
            mode=str(d["mode"]),
            processes=int(d["processes"]),
            devices=int(d["devices"]),
            wall_s=float(d["wall_s"]),
        )

    @property
    def draws(self) -> int:
        return int(self.costs.size)

    @property
    def pass_fraction(self) -> float:
        return float(np.mean(self.passed))

    def lower_bound(self, confidence: float = 0.95) -> float:
        """One-sided Clopper-Pearson lower bound of the pass probability: with this
        confidence the true fraction of passing plants is at least this."""
        from scipy.stats import beta

        k, n = int(np.sum(self.passed)), self.draws
        return 0.0 if k == 0 else float(beta.ppf(1.0 - confidence, k, n - k + 1))

    def worst(self, k: int = 5) -> list[dict]:
        """The ``k`` draws with the highest J: index, J, parameters and failed limits."""
        out = []
        for i in np.argsort(-self.costs, kind="stable")[:k]:
            failed = [
                key
                for key, (lim, upper) in self.limits.items()
                if not (self.values[key][i] < lim if upper else self.values[key][i] > lim)
            ]
            out.append(
                {
                    "draw": int(i),
                    "cost": float(self.costs[i]),
                    "parameters": {n: float(v[i]) for n, v in self.parameters.items()},
                    "failed": failed,
                    "passed": bool(self.passed[i]),
                }
            )
        return out

    def worst_case(self) -> dict[str, tuple[float, int]]:
        """Each limited quantity's worst value over the draws and the draw it came from."""
        out = {}
        for key, (_, upper) in self.limits.items():
            v = self.values[key]
            i = int(np.nanargmax(v) if upper else np.nanargmin(v))
            out[key] = (float(v[i]), i)
        return out

    def report(self, confidence: float = 0.95) -> str:
        lines = [
            f"{self.draws} {self.mode} draws ({self.processes} process(es), "
            f"{self.devices} device(s) each, {self.wall_s:.1f} s): "
            f"{int(np.sum(self.passed))} meet the spec ({100 * self.pass_fraction:.2f} %; "
            f">= {100 * self.lower_bound(confidence):.2f} % with {100 * confidence:g} % "
            "confidence)"
        ]
        for key, (v, i) in self.worst_case().items():
            lim, upper = self.limits[key]
            lines.append(
                f"  worst {key} = {v:.4g} (limit {'<' if upper else '>'} {lim:.4g}, draw {i})"
            )
        for w in self.worst(3):
            par = ", ".join(f"{n} = {v:.4g}" for n, v in w["parameters"].items())
            state = "passes" if w["passed"] else "fails " + ", ".join(w["failed"] or ["stability"])
            lines.append(f"  draw {w['draw']}: J = {w['cost']:.4g}, {state}; {par}")
        return "\n".join(lines)


def _unit_draws(seed: int, index: np.ndarray, dims: int, mode: str, draws: int) -> np.ndarray:
    """Points in the unit cube for draws ``index``: seeded uniform, or a grid."""
    if mode == "monte_carlo":
        key = jax.random.key(seed)
        u = jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), (dims,)))(
            jnp.asarray(index, jnp.uint32)
        )
        return np.asarray(u, float)
    per_axis = round(draws ** (1.0 / dims))
    digits = np.stack([(index // per_axis**d) % per_axis for d in range(dims)], axis=1)
    return digits / max(per_axis - 1, 1)


def _member_values(problem: Problem, ev) -> tuple[dict, dict, np.ndarray]:
    spec = problem.objective.spec
    m = ev.metrics
    values, limits = {}, {}
    ok = ~np.asarray(m.diverged, bool).reshape(-1)
    if ev.figures is not None:  # the linearised loop must be stable too (as Spec.check)
        radius = np.asarray(ev.figures.spectral_radius, float).reshape(ok.size, -1)
        ok &= np.nan_to_num(radius, nan=np.inf).max(axis=1) < 1.0
    for ref in spec.applicable(m):
        v = np.asarray(spec.measure(ref, m, ev.figures), float).reshape(ok.size, -1)
        upper = ref.info.upper
        v = np.where(np.isnan(v), np.inf if upper else -np.inf, v)
        v = v.max(axis=1) if upper else v.min(axis=1)
        lim = ref.limit.host_value
        values[ref.key], limits[ref.key] = v, (lim, upper)
        ok &= v < lim if upper else v > lim
    return values, limits, ok


def _shard(tree, mesh: Mesh, n: int):
    """Put the member axis (length ``n``) of every array leaf over the mesh."""
    split = NamedSharding(mesh, PartitionSpec("members"))
    whole = NamedSharding(mesh, PartitionSpec())

    def put(a):
        if eqx.is_array(a) and a.ndim >= 1 and a.shape[0] == n:
            return jax.device_put(a, split)
        return jax.device_put(a, whole) if eqx.is_array(a) else a

    return jax.tree.map(put, tree)


def verify_draws(
    problem: Problem,
    controller: AbstractController,
    ranges: Mapping[str, float | Sequence[float]],
    *,
    draws: int = 1000,
    seed: int = 0,
    mode: str = "monte_carlo",
    chunk: int = 256,
    devices=None,
) -> DrawVerification:
    """Evaluate ``controller`` on ``draws`` plant draws around ``problem``'s nominal plant.

    **Arguments:**

    - ``problem``: a one-member :class:`~gencontrol_jax.tuning.Problem` (its plant and
      scenario are the nominal case; its objective, integrator, delay, metrics and
      implementation effects are used for every draw, draw ``i`` with the noise key of
      member ``i``).
    - ``ranges``: as :func:`~gencontrol_jax.uncertainty_batch` (a relative half-range or
      an absolute ``(low, high)`` per plant parameter or exogenous schedule).
    - ``draws``: the number of draws; ``mode="grid"`` takes a dense grid of
      ``round(draws ** (1 / k))`` points per axis instead (``k`` uncertain names).
    - ``seed``: draw ``i`` depends only on ``(seed, i)``.
    - ``chunk``: draws per jitted call (memory); rounded up to a multiple of the local
      device count. ``devices``: local devices to shard a chunk over (default all).
    """
    if problem.batch_size != 1:
        raise ValueError(
            f"verify_draws: give the nominal one-member problem, got a batch of "
            f"{problem.batch_size}"
        )
    if mode not in ("monte_carlo", "grid"):
        raise ValueError(f"verify_draws: mode must be 'monte_carlo' or 'grid', got {mode!r}")
    if not (isinstance(draws, int) and draws >= 1):
        raise ValueError(f"verify_draws: draws must be a whole number >= 1, got {draws!r}")
    t0 = time.perf_counter()
    plant, scenario = problem.member(0)
    bounds = factor_bounds(plant, scenario, ranges)
    names = list(bounds)
    if mode == "grid":
        draws = round(draws ** (1.0 / len(names))) ** len(names)
    devices = list(jax.local_devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), ("members",))
    procs, me = jax.process_count(), jax.process_index()
    chunk = max(1, min(chunk, math.ceil(draws / procs)))  # every process gets a chunk
    chunk = int(math.ceil(chunk / len(devices)) * len(devices))
    n_chunks = math.ceil(draws / chunk)
    if n_chunks < procs:
        raise ValueError(
            f"verify_draws: {draws} draws in chunks of {chunk} ({len(devices)} devices per "
            f"process) leave some of the {procs} processes without a chunk; ask for at "
            f"least {procs * len(devices)} draws"
        )
    nominal = {n: nominal_of(plant, scenario, n) for n in names}
    per_member = scenario.initial is InitialCondition.STEADY_STATE
    if not per_member:  # the range's corners checked once (clear errors); draws built by array ops
        corners = np.array(np.meshgrid(*[[0, 1]] * len(names))).reshape(len(names), -1).T
        members_of(plant, scenario, [{n: bounds[n][c] for n, c in zip(names, r)} for r in corners])
    costs = np.full(draws, np.nan)
    passed = np.zeros(draws, bool)
    params: dict[str, np.ndarray] = {}
    values: dict[str, np.ndarray] = {}
    limits: dict = {}
    for c in range(me, n_chunks, procs):
        index = np.arange(c * chunk, (c + 1) * chunk)  # padded past `draws` with real draws
        u = _unit_draws(seed, index, len(names), mode, draws)
        factors = {
            n: bounds[n][0] + u[:, j] * (bounds[n][1] - bounds[n][0]) for j, n in enumerate(names)
        }
        if per_member:  # each member starts at its own equilibrium
            rows = [{n: f[i] for n, f in factors.items()} for i in range(len(index))]
            pairs = members_of(plant, scenario, rows)
            plants, scenarios = stack([p for p, _ in pairs]), stack([s for _, s in pairs])
        else:
            plants, scenarios = scaled_batch(plant, scenario, factors)
        chunk_problem = Problem.build(
            plants,
            scenarios,
            objective=problem.objective,
            integrator=problem.integrator,
            delay=problem.delay,
            metrics=problem.metrics,
            implementation=problem.implementation,
        ).replace(member_ids=jnp.asarray(index, jnp.int32))  # draw i's own noise key
        ev = evaluate(_shard(chunk_problem, mesh, chunk), controller)
        vals, limits, ok = _member_values(chunk_problem, ev)
        keep = index < draws
        idx = index[keep]
        costs[idx] = np.asarray(ev.member_costs)[keep]
        passed[idx] = ok[keep]
        for k, v in vals.items():
            values.setdefault(k, np.full(draws, np.nan))[idx] = v[keep]
    if procs > 1:
        costs, passed, values = _gather(costs, passed, values)
    # every draw's parameters, from (seed, i) alone: the same on every process
    u_all = _unit_draws(seed, np.arange(draws), len(names), mode, draws)
    for j, n in enumerate(names):
        lo, hi = bounds[n]
        params[n] = (lo + u_all[:, j] * (hi - lo)) * nominal[n]
    return DrawVerification(
        parameters=params,
        costs=costs,
        values=values,
        limits=limits,
        passed=passed,
        mode=mode,
        processes=procs,
        devices=len(devices),
        wall_s=time.perf_counter() - t0,
    )


def verify_run(
    run_dir,
    ranges: Mapping[str, float | Sequence[float]],
    *,
    draws: int = 1000,
    seed: int = 0,
    mode: str = "monte_carlo",
    chunk: int = 256,
) -> DrawVerification:
    """:func:`verify_draws` of the best design of a run folder, run in a worker process
    (the design's source may be a language model's): this process gets numbers back."""
    from .search.history import rank
    from .search.store import RunStore
    from .search.worker import Limits, WorkerPool

    store = RunStore(run_dir)
    tuned = [a for a in store.attempts() if a.ok]
    if not tuned:
        raise ValueError(f"{run_dir}: no tuned design to verify yet")
    best = min(tuned, key=rank)
    spec = best.controller_spec()
    pool = WorkerPool(
        {"problems": store.problem(), "nominal": store.config["nominal"]},
        limits=Limits(wall_time=3600.0),
        spares=False,
    )
    try:
        out = pool.run(
            {
                "task": "verify_draws",
                "controller": spec,
                "ranges": {
                    k: v if isinstance(v, int | float) else list(v) for k, v in ranges.items()
                },
                "draws": draws,
                "seed": seed,
                "mode": mode,
                "chunk": chunk,
            }
        )
    finally:
        pool.close()
    if not out.get("ok"):
        raise ValueError(f"{run_dir}: verification of the draws failed: {out.get('reason')}")
    return DrawVerification.from_dict(out["result"])


def _gather(costs, passed, values):
    """Combine the processes' per-draw arrays (each filled only at its own draws)."""
    from jax.experimental import multihost_utils

    keys = sorted(values)
    mine = ~np.isnan(costs)
    rows = np.stack([costs, passed.astype(float)] + [values[k] for k in keys])
    local = np.where(mine, rows, 0.0)
    total = np.asarray(multihost_utils.process_allgather(local)).sum(axis=0)
    return total[0], total[1] > 0.5, {k: total[2 + i] for i, k in enumerate(keys)}
