"""Controllers: the interface and the template library.

Each template is one readable source file in this folder (its source is what the
design loop shows the language model and what the rule policy edits). The registry
maps a short name to the class; ``template_source(name)`` returns the file text.
"""

from pathlib import Path

from .adaptive_smc import AdaptiveSMC as AdaptiveSMC
from .base import AbstractContinuous as AbstractContinuous
from .base import AbstractController as AbstractController
from .base import Bound as Bound
from .base import Structure as Structure
from .base import check_gains as check_gains
from .base import gain as gain
from .cascaded_pi import CascadedPI as CascadedPI
from .double_lead import DoubleLead as DoubleLead
from .lead_lag import LeadLag as LeadLag
from .motor_cascade import MotorCascade as MotorCascade
from .open_loop import OpenLoop as OpenLoop
from .pi import PI as PI
from .pi_notch import PINotch as PINotch
from .pi_voltage import PIVoltage as PIVoltage
from .pid import PID as PID
from .pid_2dof import PID2DOF as PID2DOF
from .pid_rolloff import PIDRolloff as PIDRolloff
from .pid_voltage import PIDVoltage as PIDVoltage
from .smc import SMC as SMC
from .smc_boundary_layer import SMCBoundaryLayer as SMCBoundaryLayer
from .super_twisting import SuperTwisting as SuperTwisting

TEMPLATES: dict[str, type[AbstractController]] = {
    "open_loop": OpenLoop,
    "pi_voltage": PIVoltage,
    "pid_voltage": PIDVoltage,
    "cascaded_pi": CascadedPI,
    "smc": SMC,
    "smc_boundary_layer": SMCBoundaryLayer,
    "adaptive_smc": AdaptiveSMC,
    "super_twisting": SuperTwisting,
    "pi": PI,
    "pid": PID,
    "lead_lag": LeadLag,
    "pid_2dof": PID2DOF,
    "pid_rolloff": PIDRolloff,
    "double_lead": DoubleLead,
    "pi_notch": PINotch,
    "motor_cascade": MotorCascade,
}

_HERE = Path(__file__).parent


def templates_for(plant) -> tuple[str, ...]:
    """Names of the templates written for ``plant`` (a plant or a plant class: every
    template whose ``family`` it belongs to), in registry order."""
    return tuple(name for name, cls in TEMPLATES.items() if cls.fits(plant))


def get_template(name: str) -> type[AbstractController]:
    """The template class registered under ``name``."""
    try:
        return TEMPLATES[name]
    except KeyError:
        raise ValueError(f"unknown template {name!r}; available: {sorted(TEMPLATES)}") from None


def template_source(name: str) -> str:
    """The source file of template ``name`` (self-contained; loadable by the sandbox)."""
    get_template(name)
    return (_HERE / f"{name}.py").read_text()
