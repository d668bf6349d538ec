"""Ready-made design cases: a plant, its test scenario and the objective, as one :class:`Case`.

:func:`paper_case` is the paper's boost converter; :func:`tracking_case` a reference
step on a transfer-function plant under a spec. Both return the same shape, so
either can be unpacked, handed to :meth:`Case.problem` or passed to ``design``::

    plant, scenario, objective = gc.paper_case()
    case = gc.tracking_case(gc.TransferFunctionPlant(num=[2.0], den=[1.0, 1.0]), spec)
    problem = case.problem()
"""

from typing import NamedTuple

from .objective import Objective, Spec
from .plants import AbstractPlant, BoostAveraged, TransferFunctionPlant
from .scenario import Scenario, nominal_values
from .tracking import scale_free_weights, tracking_scenario


class Case(NamedTuple):
    """A plant, the scenario it is tested on and the objective it is tuned and judged by."""

    plant: AbstractPlant
    scenario: Scenario
    objective: Objective

    def problem(self, **kwargs):
        """``Problem.build(plant, scenario, objective=objective, **kwargs)``."""
        from .tuning import Problem

        return Problem.build(self.plant, self.scenario, self.objective, **kwargs)

    def nominal_values(self) -> dict[str, float | str]:
        """:func:`~gencontrol_jax.scenario.nominal_values` of the plant and scenario."""
        return nominal_values(self.plant, self.scenario)


def paper_case(*, inductor_resistance: float = 0.0, t_end: float = 0.75) -> Case:
    """The paper's boost case: 50 V -> 100 V, L = 1 mH, C = 1100 uF, 20 kHz.

    Load steps R = 50 -> 100 ohm at 0.25 s and back to 50 ohm at 0.5 s; start-up
    from the rest state (v_C = V_in, i_L = 0); the paper's spec (overshoot < 5 %,
    steady-state error < 2 %) with the default weights.
    """
    case = BoostAveraged.default_case  # the one place the paper's numbers live
    plant = BoostAveraged(**case.parameters, inductor_resistance=inductor_resistance)
    steps = [tuple(s) for s in case.scenario["load_resistance"]]
    scenario = Scenario.build(
        t_end=t_end,
        control_period=1 / float(plant.switching_frequency),
        reference=case.scenario["reference"],
        exogenous={
            "input_voltage": case.scenario["input_voltage"],
            "load_resistance": [s for s in steps if s[0] < t_end],
        },
    )
    scenario.check(plant)
    return Case(plant, scenario, Objective())


def tracking_case(
    plant: TransferFunctionPlant,
    spec: Spec,
    *,
    t_end: float | None = None,
    control_period: float | None = None,
    max_periods: int = 2000,
    reference: float = 1.0,
) -> Case:
    """A reference step on ``plant`` under ``spec``: :func:`~gencontrol_jax.tracking.
    tracking_scenario` and :func:`~gencontrol_jax.tracking.scale_free_weights`."""
    scenario = tracking_scenario(
        plant,
        settling_time=spec.value("settling_time"),
        t_end=t_end,
        control_period=control_period,
        max_periods=max_periods,
        reference=reference,
    )
    return Case(plant, scenario, Objective(spec=spec, weights=scale_free_weights(plant, scenario)))
