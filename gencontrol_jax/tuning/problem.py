"""A tuning problem: a batch of (plant, scenario) pairs, the objective and the solver.

The batch axis is always present (a single nominal case has batch size 1), so one
code path scores a controller on the nominal case or on an uncertainty batch:
``vmap`` over the batch inside, ``vmap`` over particles outside.
"""

from dataclasses import dataclass

import equinox as eqx
import jax
import numpy as np

from ..controllers import AbstractController
from ..integrators import RK4, AbstractIntegrator
from ..metrics import Metrics, MetricsConfig, SegmentTable
from ..objective import Objective
from ..plants import AbstractPlant
from ..scenario import Scenario, batch_size_of, stack
from ..simulate import rollout


class Problem(eqx.Module):
    """Everything needed to score a controller. Build it with :meth:`build`."""

    plants: AbstractPlant
    scenarios: Scenario
    objective: Objective
    integrator: AbstractIntegrator
    delay: bool = eqx.field(static=True)
    metrics: MetricsConfig

    @classmethod
    def build(
        cls,
        plant: AbstractPlant,
        scenario: Scenario,
        *,
        objective=None,
        integrator: AbstractIntegrator = RK4(),
        delay: bool = False,
        metrics: MetricsConfig = MetricsConfig(),
    ) -> "Problem":
        """Accepts a single (plant, scenario) or a batch from ``uncertainty_batch``."""
        if batch_size_of(scenario) == 0:
            scenario.check(plant)
            plant, scenario = stack([plant]), stack([scenario])
        return cls(
            plants=plant,
            scenarios=scenario,
            objective=objective if objective is not None else Objective(),
            integrator=integrator,
            delay=delay,
            metrics=metrics,
        )

    @property
    def batch_size(self) -> int:
        return batch_size_of(self.scenarios)

    @property
    def table(self) -> SegmentTable:
        return SegmentTable.from_scenario(self.scenarios, self.metrics)

    def member(self, i: int):
        """The ``i``-th (plant, scenario) pair, unbatched."""
        return jax.tree.map(lambda a: a[i], (self.plants, self.scenarios))

    def replace(self, **changes) -> "Problem":
        fields = {f: getattr(self, f) for f in self.__dataclass_fields__}
        fields.update(changes)
        return Problem(**fields)

    def _run(self, controller: AbstractController, record: bool = False):
        def one(plant, scenario):
            return rollout(
                plant,
                controller,
                scenario,
                integrator=self.integrator,
                delay=self.delay,
                record=record,
                config=self.metrics,
            )

        return jax.vmap(one)(self.plants, self.scenarios)

    def figures(self, plant, controller, scenario, res):
        """Linear figures of one member's loop at the state its run ended in (or ``None``
        when the spec sets no linear limit)."""
        if not self.objective.spec.needs_linear:
            return None
        from ..analysis.linear import linearise, loop_figures, op_from_result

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

    def _scored(self, plant, controller, scenario):
        res = rollout(
            plant,
            controller,
            scenario,
            integrator=self.integrator,
            delay=self.delay,
            config=self.metrics,
        )
        fig = self.figures(plant, controller, scenario, res)
        j = self.objective.cost(res.metrics, self.table.durations, scenario.n_periods, fig)
        return j, res.metrics, fig

    def costs(self, controller: AbstractController):
        """Per-member J (shape ``(batch,)``), metrics and linear figures (or ``None``)."""
        return jax.vmap(lambda p, s: self._scored(p, controller, s))(self.plants, self.scenarios)

    def member_swarm_costs(self, controllers: AbstractController) -> jax.Array:
        """J of a swarm (controllers with a leading particle axis) on every member.

        Returns shape ``(batch, particles)``.
        """

        def member(plant, scenario):
            return jax.vmap(lambda ctrl: self._scored(plant, ctrl, scenario)[0])(controllers)

        return jax.vmap(member)(self.plants, self.scenarios)

    def cost(self, controller: AbstractController) -> jax.Array:
        """Aggregated J over the batch (the PSO fitness)."""
        return self.objective.combine(self.costs(controller)[0])


@dataclass(frozen=True)
class Evaluation:
    """Host-side result of scoring one controller on a problem."""

    cost: float
    member_costs: np.ndarray
    metrics: Metrics
    spec: dict
    passed: bool
    nominal_passed: bool
    terms: dict
    n_periods: int
    segment_durations: tuple[float, ...]
    trajectory: dict | None = None
    figures: object = None  # LoopFigures with a batch axis, when the spec needs them

    def summary(self) -> dict:
        """Worst-case metrics plus every spec quantity (linear figures included when
        computed), as host floats: what reports and the run log show."""
        from ..objective import spec_values

        out = self.metrics.summary()
        out.update(spec_values(self.metrics, self.figures))
        out.update({f"linear_{k}": v for k, v in (self.linear_summary() or {}).items()})
        return out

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


@eqx.filter_jit
def _evaluate(problem: Problem, controller, record: bool):
    j, m, fig = problem.costs(controller)
    table = problem.table
    terms = jax.vmap(
        lambda mm, ff: problem.objective.terms(mm, table.durations, problem.scenarios.n_periods, ff)
    )(m, fig)
    traj = problem._run(controller, record=True).trajectory if record else None
    return problem.objective.combine(j), j, m, terms, traj, fig


def evaluate(problem: Problem, controller: AbstractController, *, record: bool = False):
    """Score ``controller``: J, per-member J, metrics, spec check (worst case and nominal)."""
    j, js, m, terms, traj, fig = _evaluate(problem, controller, record)
    m_host = jax.tree.map(np.asarray, m)
    fig = jax.tree.map(np.asarray, fig) if fig is not None else None
    spec = problem.objective.spec
    nominal = jax.tree.map(lambda a: a[0], m_host)
    fig_nominal = jax.tree.map(lambda a: a[0], fig) if fig is not None else None
    return Evaluation(
        cost=float(j),
        member_costs=np.asarray(js),
        metrics=m_host,
        spec=spec.check(m_host, fig),
        passed=spec.passed(m_host, fig),
        nominal_passed=spec.passed(nominal, fig_nominal),
        terms={k: float(np.mean(v)) for k, v in terms.items()},
        n_periods=problem.scenarios.n_periods,
        segment_durations=tuple(float(d) for d in problem.table.durations),
        trajectory=jax.tree.map(np.asarray, traj) if record else None,
        figures=fig,
    )


__all__ = ["Evaluation", "Problem", "evaluate"]
