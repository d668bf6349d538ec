"""gencontrol_jax: autonomous controller design with JAX.

A language model (or the offline rule policy) proposes controller structures,
evosax PSO tunes their gains, and a JAX closed-loop simulation scores every
candidate. See README.md for the tour.
"""

from typing import TYPE_CHECKING

from ._lazy import lazy_names as _lazy_names

if TYPE_CHECKING:  # what static tools see: the names, imported eagerly
    from . import controllers as controllers
    from . import plants as plants
    from ._devices import use_host_devices as use_host_devices
    from .cases import Case as Case
    from .cases import paper_case as paper_case
    from .cases import tracking_case as tracking_case
    from .codegen import controller_cost as controller_cost
    from .codegen import export_c as export_c
    from .codegen import generate_c as generate_c
    from .controllers import TEMPLATES as TEMPLATES
    from .controllers import AbstractController as AbstractController
    from .controllers import Bound as Bound
    from .controllers import get_template as get_template
    from .controllers import template_source as template_source
    from .implementation import Implementation as Implementation
    from .implementation import Sensor as Sensor
    from .integrators import RK4 as RK4
    from .integrators import Diffrax as Diffrax
    from .metrics import Band as Band
    from .metrics import Metrics as Metrics
    from .metrics import MetricsConfig as MetricsConfig
    from .metrics import SegmentKind as SegmentKind
    from .metrics import metrics_from_trajectory as metrics_from_trajectory
    from .montecarlo import DrawVerification as DrawVerification
    from .montecarlo import verify_draws as verify_draws
    from .montecarlo import verify_run as verify_run
    from .objective import Limit as Limit
    from .objective import Objective as Objective
    from .objective import Quantity as Quantity
    from .objective import Spec as Spec
    from .objective import Weights as Weights
    from .plants import PLANTS as PLANTS
    from .plants import PMSM as PMSM
    from .plants import AbstractBoost as AbstractBoost
    from .plants import AbstractBuck as AbstractBuck
    from .plants import AbstractBuckBoost as AbstractBuckBoost
    from .plants import AbstractConverter as AbstractConverter
    from .plants import AbstractLTI as AbstractLTI
    from .plants import AbstractMotorDrive as AbstractMotorDrive
    from .plants import AbstractPlant as AbstractPlant
    from .plants import BoostAveraged as BoostAveraged
    from .plants import BoostCPLAveraged as BoostCPLAveraged
    from .plants import BoostCPLSwitched as BoostCPLSwitched
    from .plants import BoostSwitched as BoostSwitched
    from .plants import Buck as Buck
    from .plants import BuckAveraged as BuckAveraged
    from .plants import BuckBoostAveraged as BuckBoostAveraged
    from .plants import BuckBoostSwitched as BuckBoostSwitched
    from .plants import BuckSwitched as BuckSwitched
    from .plants import DCMotor as DCMotor
    from .plants import Topology as Topology
    from .plants import TransferFunctionPlant as TransferFunctionPlant
    from .precision import enable_float64 as enable_float64
    from .scenario import Scenario as Scenario
    from .scenario import nominal_values as nominal_values
    from .scenario import step_scenario as step_scenario
    from .scenario import uncertainty_batch as uncertainty_batch
    from .simulation import simulate as simulate
    from .tuning import Problem as Problem
    from .tuning import evaluate as evaluate
    from .tuning import tune as tune
    from .verdict import CheckKind as CheckKind
    from .verdict import Verdict as Verdict
    from .verdict import verify as verify

#: each public name -> the module that defines it, imported on first use (PEP 562): an
#: ``import gencontrol_jax`` (the ``gencontrol`` command's first step) costs no JAX
#: import, so the command can start the run's first candidate worker at once
_LAZY = {
    "controllers": None,  # a subpackage
    "plants": None,  # a subpackage
    "use_host_devices": "._devices",
    "Case": ".cases",
    "paper_case": ".cases",
    "tracking_case": ".cases",
    "controller_cost": ".codegen",
    "export_c": ".codegen",
    "generate_c": ".codegen",
    "TEMPLATES": ".controllers",
    "AbstractController": ".controllers",
    "Bound": ".controllers",
    "get_template": ".controllers",
    "template_source": ".controllers",
    "Implementation": ".implementation",
    "Sensor": ".implementation",
    "RK4": ".integrators",
    "Diffrax": ".integrators",
    "Band": ".metrics",
    "Metrics": ".metrics",
    "MetricsConfig": ".metrics",
    "SegmentKind": ".metrics",
    "metrics_from_trajectory": ".metrics",
    "DrawVerification": ".montecarlo",
    "verify_draws": ".montecarlo",
    "verify_run": ".montecarlo",
    "Limit": ".objective",
    "Objective": ".objective",
    "Quantity": ".objective",
    "Spec": ".objective",
    "Weights": ".objective",
    "PLANTS": ".plants",
    "PMSM": ".plants",
    "AbstractBoost": ".plants",
    "AbstractBuck": ".plants",
    "AbstractBuckBoost": ".plants",
    "AbstractConverter": ".plants",
    "AbstractLTI": ".plants",
    "AbstractMotorDrive": ".plants",
    "AbstractPlant": ".plants",
    "BoostAveraged": ".plants",
    "BoostCPLAveraged": ".plants",
    "BoostCPLSwitched": ".plants",
    "BoostSwitched": ".plants",
    "Buck": ".plants",
    "BuckAveraged": ".plants",
    "BuckBoostAveraged": ".plants",
    "BuckBoostSwitched": ".plants",
    "BuckSwitched": ".plants",
    "DCMotor": ".plants",
    "Topology": ".plants",
    "TransferFunctionPlant": ".plants",
    "enable_float64": ".precision",
    "Scenario": ".scenario",
    "nominal_values": ".scenario",
    "step_scenario": ".scenario",
    "uncertainty_batch": ".scenario",
    "simulate": ".simulation",
    "Problem": ".tuning",
    "evaluate": ".tuning",
    "tune": ".tuning",
    "CheckKind": ".verdict",
    "Verdict": ".verdict",
    "verify": ".verdict",
}


__getattr__, __dir__ = _lazy_names(__name__, _LAZY)


#: the public API: every name above, re-exported explicitly (``from gencontrol_jax import *``)
__all__ = [
    "PLANTS",
    "PMSM",
    "RK4",
    "TEMPLATES",
    "AbstractBoost",
    "AbstractBuck",
    "AbstractBuckBoost",
    "AbstractController",
    "AbstractConverter",
    "AbstractLTI",
    "AbstractMotorDrive",
    "AbstractPlant",
    "Band",
    "BoostAveraged",
    "BoostCPLAveraged",
    "BoostCPLSwitched",
    "BoostSwitched",
    "Bound",
    "Buck",
    "BuckAveraged",
    "BuckBoostAveraged",
    "BuckBoostSwitched",
    "BuckSwitched",
    "Case",
    "CheckKind",
    "DCMotor",
    "Diffrax",
    "DrawVerification",
    "Implementation",
    "Limit",
    "Metrics",
    "MetricsConfig",
    "Objective",
    "Problem",
    "Quantity",
    "Scenario",
    "SegmentKind",
    "Sensor",
    "Spec",
    "Topology",
    "TransferFunctionPlant",
    "Verdict",
    "Weights",
    "controller_cost",
    "controllers",
    "enable_float64",
    "evaluate",
    "export_c",
    "generate_c",
    "get_template",
    "metrics_from_trajectory",
    "nominal_values",
    "paper_case",
    "plants",
    "simulate",
    "step_scenario",
    "template_source",
    "tracking_case",
    "tune",
    "uncertainty_batch",
    "use_host_devices",
    "verify",
    "verify_draws",
    "verify_run",
]
