"""A tuning problem: a batch of (plant, scenario) pairs, the objective and the solver.

The batch axis is always present (a single nominal case has batch size 1), so one
code path scores a controller on the nominal case or on an uncertainty batch:
``vmap`` over the batch for one controller (a one-member batch: the member itself,
the axis added after), and for a swarm one ``vmap`` over every (member, particle) pair.
"""

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _program_cache as program_cache
from ..controllers import AbstractController
from ..implementation import Implementation
from ..integrators import RK4, AbstractIntegrator
from ..metrics import Metrics, MetricsConfig, SegmentTable
from ..objective import Objective
from ..plants import AbstractPlant
from ..scenario import Scenario, batch_size_of, stack
from ..simulation import rollout


class Problem(eqx.Module):
    """Everything needed to score a controller. Build it with :meth:`build`."""

    plants: AbstractPlant
    scenarios: Scenario
    objective: Objective
    integrator: AbstractIntegrator
    delay: bool = eqx.field(static=True)
    metrics: MetricsConfig
    implementation: Implementation | None = None
    # the members' indices for their noise keys (None: 0 .. batch - 1); a chunk of a
    # larger set of draws gives its members their global indices (montecarlo.verify_draws)
    member_ids: jax.Array | None = None
    # the plants' parameters that are exactly 0 in every member (AbstractPlant.exact_zeros,
    # from the concrete plants): the simulations leave their terms out. build and replace
    # set it; a problem whose plants were changed otherwise (eqx.tree_at) is brought up
    # to date by evaluate and tune (with_current_zeros)
    zeros: tuple[str, ...] = eqx.field(static=True, default=())

    @classmethod
    def build(
        cls,
        plant: AbstractPlant,
        scenario: Scenario,
        objective=None,
        *,
        integrator: AbstractIntegrator = RK4(),
        delay: bool = False,
        metrics: MetricsConfig | None = None,
        implementation: Implementation | None = None,
    ) -> "Problem":
        """Accepts a single (plant, scenario) or a batch from ``uncertainty_batch``.

        ``Problem.build(*gc.paper_case())`` builds a :class:`~gencontrol_jax.Case`'s
        problem (plant, scenario, objective, in that order).

        ``metrics`` defaults to what the objective's spec needs (its bands and
        steady-state window, :meth:`Spec.metrics_config`). ``implementation``: the
        ADC, noise, filter and PWM effects every evaluation runs with (``None``: the
        ideal loop); batch member ``i`` draws its noise with ``for_member(i)``, the same
        for every particle of a swarm.
        """
        if batch_size_of(scenario) == 0:
            scenario.check(plant)
            plant, scenario = stack([plant]), stack([scenario.resolved(plant)])
        objective = objective if objective is not None else Objective()
        return cls(
            plants=plant,
            scenarios=scenario,
            objective=objective,
            integrator=integrator,
            delay=delay,
            metrics=objective.spec.metrics_config(metrics),
            implementation=implementation,
            zeros=plant.exact_zeros(),
        )

    @property
    def batch_size(self) -> int:
        return batch_size_of(self.scenarios)

    @property
    def table(self) -> SegmentTable:
        return SegmentTable.from_scenario(self.scenarios, self.metrics)

    def member(self, i: int):
        """The ``i``-th (plant, scenario) pair, unbatched (indexed on the host: no
        program is compiled for the slices, as eager indexing would)."""
        return jax.tree.map(lambda a: _take(a, i), (self.plants, self.scenarios))

    def leads(self, other: "Problem") -> bool:
        """Is this problem's first member ``other`` (a one-member problem), with the same
        objective and solver? Then ``other``'s evaluation is member 0 of this one's."""
        if other.batch_size != 1 or self.delay != other.delay:
            return False
        mine = jax.tree.map(lambda a: np.asarray(a)[:1], (self.plants, self.scenarios))
        theirs = (other.plants, other.scenarios)
        if jax.tree.structure(mine) != jax.tree.structure(theirs):
            return False
        same = [
            np.array_equal(np.asarray(a), np.asarray(b))
            for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(theirs))
        ]
        rest = (self.objective, self.integrator, self.metrics, self.implementation)
        other_rest = (other.objective, other.integrator, other.metrics, other.implementation)
        same_rest = jax.tree.structure(rest) == jax.tree.structure(other_rest) and all(
            np.array_equal(np.asarray(a), np.asarray(b))
            for a, b in zip(jax.tree.leaves(rest), jax.tree.leaves(other_rest))
        )
        return all(same) and same_rest

    def replace(self, **changes) -> "Problem":
        fields = {f: getattr(self, f) for f in self.__dataclass_fields__}
        fields.update(changes)
        if "plants" in changes and "zeros" not in changes:
            fields["zeros"] = changes["plants"].exact_zeros()
        return Problem(**fields)

    def with_current_zeros(self) -> "Problem":
        """This problem with :attr:`zeros` read again from its plants' values (where
        they are concrete): a parameter that is no longer 0 is computed again, one that
        became 0 is left out."""
        names = {n for term in self.plants.zero_foldable for n in term}
        if any(isinstance(getattr(self.plants, n), jax.core.Tracer) for n in names):
            return self
        zeros = self.plants.exact_zeros()
        return self if zeros == self.zeros else self.replace(zeros=zeros)

    def figures(self, plant, controller, scenario, res):
        """Linear figures of one member's loop at the state its run ended in (or ``None``
        when the spec sets no linear limit)."""
        if not self.objective.spec.needs_linear:
            return None
        from ..analysis.linearise import linearise, loop_figures, op_from_result

        r, w = scenario.signals(scenario.n_periods - 1)
        # the period map is differentiated forward-mode; an adaptive diffrax solve is
        # not (custom VJP), so a reference-solver problem linearises with fine RK4
        integrator = self.integrator if isinstance(self.integrator, RK4) else RK4(substeps=8)
        lin = linearise(
            plant,
            controller,
            op_from_result(res, r, w),
            scenario.control_period,
            integrator=integrator,
            delay=self.delay,
        )
        return loop_figures(lin)

    @property
    def ideal(self) -> "Problem":
        """The same problem on the ideal loop (no implementation effects)."""
        return self.replace(implementation=None)

    def _member_implementation(self, index):
        if self.implementation is None:
            return None
        return self.implementation.for_member(index)

    def _scored(self, plant, controller, scenario, record: bool = False, impl=None):
        res = rollout(
            plant,
            controller,
            scenario,
            integrator=self.integrator,
            delay=self.delay,
            record=record,
            config=self.metrics,
            implementation=impl,
            zeros=self.zeros,
        )
        fig = self.figures(plant, controller, scenario, res)
        j, terms = self.objective.cost_and_terms(res.metrics, fig)
        return j, res.metrics, fig, res.trajectory, terms

    def costs(self, controller: AbstractController, record: bool = False):
        """Per-member J (shape ``(batch,)``), metrics, linear figures (or ``None``) and
        the trajectories (``None`` unless ``record``), from one simulation per member."""

        member = self.member_fn(controller, record)
        if self.batch_size == 1:
            # one member (the nominal case, a reference solve): simulated as it is, the
            # member axis added after. A vmap of one batches every loop of the
            # simulation (a diffrax solve's while loops became loops over a batch with
            # a select at every step) and traced the scan body a second time; without
            # it, to the same bits, the reference solve's first evaluation took 0.79 of
            # the time and the fixed step's 0.74 (benchmarks/compile_breakdown.py
            # --one-member-baseline)
            p, s = jax.tree.map(lambda a: a[0], (self.plants, self.scenarios))
            out = member(p, s, self._ids()[0])
            return jax.tree.map(lambda a: jnp.expand_dims(a, 0), out)
        return jax.vmap(member)(self.plants, self.scenarios, self._ids())

    def member_fn(self, controller: AbstractController, record: bool = False):
        """``f(plant, scenario, index) -> (J, metrics, figures, trajectory)``: one
        member's simulation, from its plant, scenario and member index (its noise key);
        :meth:`costs` maps it over the batch."""

        def member(p, s, i):
            return self._scored(p, controller, s, record, self._member_implementation(i))[:4]

        return member

    def _ids(self):
        return np.arange(self.batch_size) if self.member_ids is None else self.member_ids

    def member_swarm_costs(self, controllers: AbstractController) -> jax.Array:
        """J of a swarm (controllers with a leading particle axis) on every member.

        Returns shape ``(batch, particles)``.
        """
        return self.member_swarm_scores(controllers)[0]

    def member_swarm_scores(self, controllers: AbstractController, details: bool = False):
        """``(costs, details)``: J of a swarm (controllers with a leading particle axis)
        on every member, shape ``(batch, particles)``, and with ``details`` what
        :func:`evaluate` reports of each particle from the same simulations (``None``
        without): ``{"member_costs", "metrics", "figures", "terms"}``, every leaf with
        leading axes ``(particles, batch)``.
        """
        n_members = self.batch_size
        n_particles = jax.tree.leaves(controllers)[0].shape[0]

        # One flat lane axis, member-major (lane = member * particles + particle): each
        # lane carries its member's plant and scenario and its particle's gains, so
        # XLA's loops run over members x particles at once (a [members, particles]
        # nesting ran each member's particles as a separate short row).
        def per_member(a):
            return jnp.repeat(a, n_particles, axis=0)

        def per_particle(a):
            return jnp.tile(a, (n_members,) + (1,) * (jnp.ndim(a) - 1))

        plants, scenarios, ids = jax.tree.map(
            per_member, (self.plants, self.scenarios, jnp.asarray(self._ids()))
        )

        def lane(plant, scenario, index, ctrl):
            # one noise key per member, shared by its particles: common random numbers
            impl = self._member_implementation(index)
            j, m, fig, _, terms = self._scored(plant, ctrl, scenario, impl=impl)
            if not details:
                return j, None
            return j, {"metrics": m, "figures": fig, "terms": terms}

        costs, out = jax.vmap(lane)(plants, scenarios, ids, jax.tree.map(per_particle, controllers))
        costs = costs.reshape(n_members, n_particles)
        if details:
            # (lane = member * particles + particle) -> (particle, member, ...)
            out = jax.tree.map(
                lambda a: jnp.swapaxes(a.reshape(n_members, n_particles, *a.shape[1:]), 0, 1),
                out,
            )
            out["member_costs"] = costs.T
        return costs, out

    def cost(self, controller: AbstractController) -> jax.Array:
        """Aggregated J over the batch (the PSO fitness)."""
        return self.objective.combine(self.costs(controller)[0])


@dataclass(frozen=True)
class Evaluation:
    """Host-side result of scoring one controller on a problem.

    ``terms``: J's named terms, aggregated over the batch as J is (the mean over
    members, or the worst member's terms), so they sum to ``cost``;
    ``member_terms`` the same per member.
    """

    cost: float
    member_costs: np.ndarray
    metrics: Metrics
    spec: dict
    passed: bool
    nominal_passed: bool
    terms: dict
    member_terms: dict
    objective: Objective
    trajectory: dict | None = None
    figures: object = None  # LoopFigures with a batch axis, when the spec needs them
    implementation: str = ""  # the loop's implementation effects ("": the ideal loop)

    @property
    def n_periods(self) -> int:
        return self.metrics.n_periods

    @property
    def segment_durations(self) -> tuple[float, ...]:
        return self.metrics.durations

    @property
    def failures(self) -> list[dict]:
        """The failed checks (``spec`` entries that did not pass), with their keys."""
        return [{"key": k, **c} for k, c in self.spec.items() if not c["passed"]]

    def summary(self) -> dict:
        """Worst-case metrics plus every spec quantity (linear figures included when
        computed), as host floats: what reports and the run log show."""
        from ..objective import spec_values

        out = spec_values(self.metrics, self.figures, self.objective.spec)
        out.update({f"linear_{k}": v for k, v in (self.linear_summary() or {}).items()})
        return out

    def term_table(self) -> list[dict]:
        """J explained: one row per term with the measured value's normalised size,
        its weight and its contribution (the aggregate over the batch)."""
        member = self._aggregate_member()
        m = jax.tree.map(lambda a: a[member], self.metrics) if member is not None else None
        from ..objective import SHAPE_TERMS, term_scale_text

        w = self.objective.weights.host()
        refs = {}
        if m is not None:
            for r in self.objective.spec.applicable(m):
                refs[r.key] = r
                refs.setdefault(r.quantity.value, r)
        rows = []
        for key, contribution in self.terms.items():
            weight_name = next((wn for t, wn, _ in SHAPE_TERMS if key.startswith(t)), key)
            weight = w.get(weight_name, float("nan"))
            ref = refs.get(key)
            rows.append(
                {
                    "term": key,
                    "weight": weight,
                    "limit": ref.limit.host_value if ref is not None else None,
                    "normalised": contribution / weight if weight else 0.0,
                    "scale": term_scale_text(key, ref, w),
                    "contribution": contribution,
                    "share": contribution / self.cost if self.cost else 0.0,
                }
            )
        return rows

    def member(self, i: int) -> "Evaluation":
        """The evaluation of batch member ``i`` alone (as if scored on a problem of that
        one member): no new simulation."""

        def take(tree):
            return jax.tree.map(lambda a: a[i : i + 1], tree) if tree is not None else None

        m, fig = take(self.metrics), take(self.figures)
        spec = self.objective.spec
        terms = {k: float(v[i]) for k, v in self.member_terms.items()}
        return Evaluation(
            cost=float(self.member_costs[i]),
            member_costs=self.member_costs[i : i + 1],
            metrics=m,
            spec=spec.check(m, fig),
            passed=spec.passed(m, fig),
            nominal_passed=spec.passed(m, fig),
            terms=terms,
            member_terms={k: v[i : i + 1] for k, v in self.member_terms.items()},
            objective=self.objective,
            trajectory=take(self.trajectory),
            figures=fig,
            implementation=self.implementation,
        )

    def _aggregate_member(self) -> int | None:
        if self.objective.aggregate == "worst":
            return int(np.argmax(self.member_costs))
        return 0

    def linear_summary(self) -> dict | None:
        """Worst-case linear figures over the batch (host floats), if computed."""
        if self.figures is None:
            return None
        f = self.figures
        return {
            "phase_margin": float(np.min(f.phase_margin)),
            "gain_margin": float(np.min(f.gain_margin)),
            "sensitivity_peak": float(np.max(f.sensitivity_peak)),
            "max_pole_real": float(np.max(f.max_pole_real)),
            "spectral_radius": float(np.max(f.spectral_radius)),
            "bandwidth": float(np.min(f.bandwidth)),
        }


def _take(a, i: int):
    """``a[i]``: a concrete, strongly typed numeric array is indexed in numpy and put
    back on the device (same dtype); a tracer, a weakly typed array or a PRNG key array
    is indexed as usual."""
    if (
        isinstance(a, jax.core.Tracer)
        or not isinstance(a, jax.Array)
        or jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key)
        or a.weak_type
    ):
        return a[i]
    return jax.device_put(np.asarray(a)[i])


@program_cache.jit
def _evaluate(problem: Problem, controller, record: bool):
    j, m, fig, traj = problem.costs(controller, record)
    terms = jax.vmap(problem.objective.terms)(m, fig)
    return problem.objective.combine(j), j, m, terms, traj, fig


def evaluate(problem: Problem, controller: AbstractController, *, record: bool = False):
    """Score ``controller``: J, per-member J, metrics, spec check (worst case and nominal),
    and with ``record`` the trajectories (from the same simulations)."""
    problem = problem.with_current_zeros()
    j, js, m, terms, traj, fig = _evaluate(problem, controller, record)
    return _evaluation(problem, float(j), js, m, terms, fig, traj if record else None)


def _evaluation(problem: Problem, cost: float, js, m, terms, fig, traj=None) -> "Evaluation":
    """The :class:`Evaluation` of one controller from its simulations' outputs (every
    leaf with the batch axis first): J, per-member J, metrics, terms, linear figures
    (or ``None``) and trajectories (or ``None``)."""
    m_host = jax.tree.map(np.asarray, m)
    fig = jax.tree.map(np.asarray, fig) if fig is not None else None
    spec = problem.objective.spec
    nominal = jax.tree.map(lambda a: a[0], m_host)
    fig_nominal = jax.tree.map(lambda a: a[0], fig) if fig is not None else None
    js = np.asarray(js)
    member_terms = {k: np.asarray(v) for k, v in terms.items()}
    if problem.objective.aggregate == "worst":
        worst = int(np.argmax(js))
        agg = {k: float(v[worst]) for k, v in member_terms.items()}
    else:
        agg = {k: float(np.mean(v)) for k, v in member_terms.items()}
    return Evaluation(
        cost=cost,
        member_costs=js,
        metrics=m_host,
        spec=spec.check(m_host, fig),
        passed=spec.passed(m_host, fig),
        nominal_passed=spec.passed(nominal, fig_nominal),
        terms=agg,
        member_terms=member_terms,
        objective=problem.objective,
        trajectory=jax.tree.map(np.asarray, traj) if traj is not None else None,
        figures=fig,
        implementation=(
            problem.implementation.describe() if problem.implementation is not None else ""
        ),
    )


def evaluation_from_swarm(problem: Problem, cost: float, details: dict) -> "Evaluation":
    """The :class:`Evaluation` of a swarm's particle from what the swarm program computed
    for it (:meth:`Problem.member_swarm_scores` with ``details``, the particle's slice):
    the simulations its J came from, no new ones."""
    return _evaluation(
        problem,
        cost,
        details["member_costs"],
        details["metrics"],
        details["terms"],
        details["figures"],
    )


def evaluate_nominal_and_batch(
    nominal: Problem,
    batch: Problem | None,
    controller: AbstractController,
    *,
    record=False,
    scored: "Evaluation | None" = None,
) -> tuple[Evaluation, Evaluation | None]:
    """``(nominal evaluation, batch evaluation or None)``. When the batch starts with the
    nominal case (:meth:`Problem.leads`), the nominal evaluation is the batch's member 0:
    one simulation and one compile, and the nominal figures are those the batch has.

    ``scored``: ``controller``'s evaluation on the batch (the nominal problem without
    one) that its tuning computed (:attr:`TuneResult.evaluation`), used instead of a new
    simulation where it covers what is asked (not with ``record``)."""
    if scored is not None:
        want = (batch or nominal).batch_size
        if len(scored.member_costs) != want:
            raise ValueError(
                f"evaluate_nominal_and_batch: the scored evaluation has "
                f"{len(scored.member_costs)} members, the problem it stands for {want}"
            )
        if record:  # (trajectories: a new simulation)
            scored = None
    first = batch if batch is not None else nominal
    ev_first = scored if scored is not None else evaluate(first, controller, record=record)
    if batch is None:
        return ev_first, None
    if batch.leads(nominal):
        return ev_first.member(0), ev_first
    return evaluate(nominal, controller, record=record), ev_first


__all__ = [
    "Evaluation",
    "Problem",
    "evaluate",
    "evaluate_nominal_and_batch",
    "evaluation_from_swarm",
]
