"""Plant models. Every plant is an :class:`AbstractPlant`; the registry maps names to classes."""

from ._base import AbstractPlant as AbstractPlant
from ._base import Exogenous as Exogenous
from ._base import Measurement as Measurement
from ._base import Physics as Physics
from ._families import AbstractConverter as AbstractConverter
from ._families import AbstractLTI as AbstractLTI
from ._families import AbstractMotorDrive as AbstractMotorDrive
from ._families import Topology as Topology
from .boost import AbstractBoost as AbstractBoost
from .boost import BoostAveraged as BoostAveraged
from .boost import BoostCPLAveraged as BoostCPLAveraged
from .boost import BoostCPLSwitched as BoostCPLSwitched
from .boost import BoostSwitched as BoostSwitched
from .buck import AbstractBuck as AbstractBuck
from .buck import Buck as Buck
from .buck import BuckAveraged as BuckAveraged
from .buck import BuckSwitched as BuckSwitched
from .buck_boost import AbstractBuckBoost as AbstractBuckBoost
from .buck_boost import BuckBoostAveraged as BuckBoostAveraged
from .buck_boost import BuckBoostSwitched as BuckBoostSwitched
from .motor import PMSM as PMSM
from .motor import DCMotor as DCMotor
from .tf import TransferFunctionPlant as TransferFunctionPlant

PLANTS: dict[str, type[AbstractPlant]] = {
    "boost": BoostAveraged,
    "boost_switched": BoostSwitched,
    "boost_cpl": BoostCPLAveraged,
    "boost_cpl_switched": BoostCPLSwitched,
    "buck": BuckAveraged,
    "buck_switched": BuckSwitched,
    "buck_boost": BuckBoostAveraged,
    "buck_boost_switched": BuckBoostSwitched,
    "tf": TransferFunctionPlant,
    "dc_motor": DCMotor,
    "pmsm": PMSM,
}
