"""The cost of a controller on a microcontroller: operations per control period (counted
on the traced step, after the gains and the control period are folded in) and the
number of state values carried from one period to the next."""

import dataclasses
from collections.abc import Sequence

from ..controllers.base import AbstractController
from .scalar import op_counts
from .trace import lower, trace_controller


@dataclasses.dataclass(frozen=True)
class ControllerCost:
    """``ops_per_step``: scalar operations of one period (``op_counts`` by category);
    ``init_ops``: those of ``init_state``; ``state_size``: scalar state values;
    ``state``: each state leaf's shape by its pytree path."""

    ops_per_step: int
    op_counts: dict[str, int]
    init_ops: int
    state_size: int
    state: dict[str, tuple[int, ...]]

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["state"] = {k: list(v) for k, v in self.state.items()}
        return d


def controller_cost(
    controller: AbstractController, nominal: dict, *, measurements: Sequence[str] | None = None
) -> ControllerCost:
    """Operations per step and state size of ``controller`` (traced in this process).

    The count is that of the C export (:func:`~gencontrol_jax.codegen.generate_c`): one
    per arithmetic operation, comparison, select, min/max/abs/sign, math function or
    conversion left after constant folding; an integer power counts its multiplications.
    Raises :class:`~gencontrol_jax.codegen.UnsupportedPrimitive` like the export.

    Example::

        cost = controller_cost(gc.get_template("smc").default(nominal), nominal)
        cost.ops_per_step, cost.state_size
    """
    lowered = lower(trace_controller(controller, nominal, measurements=measurements))
    counts = op_counts(lowered.step_ops())
    leaves = lowered.trace.state
    return ControllerCost(
        ops_per_step=sum(counts.values()),
        op_counts=counts,
        init_ops=len(lowered.init_ops()),
        state_size=sum(leaf.size for leaf in leaves),
        state={leaf.path: leaf.shape for leaf in leaves},
    )
