"""gencontrol_jax: autonomous controller design with JAX.

A language model (or the offline rule policy) proposes controller structures,
evosax PSO tunes their gains, and a JAX closed-loop simulation scores every
candidate. See README.md for the tour.
"""

from ._devices import configure_host_devices

configure_host_devices()

from . import controllers as controllers  # noqa: E402
from . import plants as plants  # noqa: E402
from .codegen import controller_cost as controller_cost  # noqa: E402
from .codegen import export_c as export_c  # noqa: E402
from .codegen import generate_c as generate_c  # noqa: E402
from .controllers import TEMPLATES as TEMPLATES  # noqa: E402
from .controllers import AbstractController as AbstractController  # noqa: E402
from .controllers import Bound as Bound  # noqa: E402
from .controllers import get_template as get_template  # noqa: E402
from .controllers import template_source as template_source  # noqa: E402
from .integrators import RK4 as RK4  # noqa: E402
from .integrators import Diffrax as Diffrax  # noqa: E402
from .metrics import Band as Band  # noqa: E402
from .metrics import Metrics as Metrics  # noqa: E402
from .metrics import MetricsConfig as MetricsConfig  # noqa: E402
from .metrics import SegmentKind as SegmentKind  # noqa: E402
from .metrics import metrics_from_trajectory as metrics_from_trajectory  # noqa: E402
from .objective import Limit as Limit  # noqa: E402
from .objective import Objective as Objective  # noqa: E402
from .objective import Quantity as Quantity  # noqa: E402
from .objective import Spec as Spec  # noqa: E402
from .objective import Weights as Weights  # noqa: E402
from .plants import PLANTS as PLANTS  # noqa: E402
from .plants import PMSM as PMSM  # noqa: E402
from .plants import AbstractBoost as AbstractBoost  # noqa: E402
from .plants import AbstractBuck as AbstractBuck  # noqa: E402
from .plants import AbstractBuckBoost as AbstractBuckBoost  # noqa: E402
from .plants import AbstractConverter as AbstractConverter  # noqa: E402
from .plants import AbstractLTI as AbstractLTI  # noqa: E402
from .plants import AbstractMotorDrive as AbstractMotorDrive  # noqa: E402
from .plants import AbstractPlant as AbstractPlant  # noqa: E402
from .plants import BoostAveraged as BoostAveraged  # noqa: E402
from .plants import BoostCPLAveraged as BoostCPLAveraged  # noqa: E402
from .plants import BoostCPLSwitched as BoostCPLSwitched  # noqa: E402
from .plants import BoostSwitched as BoostSwitched  # noqa: E402
from .plants import Buck as Buck  # noqa: E402
from .plants import BuckAveraged as BuckAveraged  # noqa: E402
from .plants import BuckBoostAveraged as BuckBoostAveraged  # noqa: E402
from .plants import BuckBoostSwitched as BuckBoostSwitched  # noqa: E402
from .plants import BuckSwitched as BuckSwitched  # noqa: E402
from .plants import DCMotor as DCMotor  # noqa: E402
from .plants import Topology as Topology  # noqa: E402
from .plants import TransferFunctionPlant as TransferFunctionPlant  # noqa: E402
from .precision import enable_float64 as enable_float64  # noqa: E402
from .scenario import Scenario as Scenario  # noqa: E402
from .scenario import nominal_values as nominal_values  # noqa: E402
from .scenario import paper_case as paper_case  # noqa: E402
from .scenario import step_scenario as step_scenario  # noqa: E402
from .scenario import uncertainty_batch as uncertainty_batch  # noqa: E402
from .simulate import simulate as simulate  # noqa: E402
from .tracking import tracking_case as tracking_case  # noqa: E402
from .tuning import Problem as Problem  # noqa: E402
from .tuning import evaluate as evaluate  # noqa: E402
from .tuning import tune as tune  # noqa: E402
from .verdict import CheckKind as CheckKind  # noqa: E402
from .verdict import Verdict as Verdict  # noqa: E402
from .verdict import verify as verify  # noqa: E402
