"""Plant models. Every plant is an :class:`AbstractPlant`; the registry maps names to classes."""

from ._base import AbstractPlant as AbstractPlant
from ._base import Exogenous as Exogenous
from ._base import Measurement as Measurement
from .boost import AbstractBoost as AbstractBoost
from .boost import BoostAveraged as BoostAveraged
from .boost import BoostSwitched as BoostSwitched
from .buck import Buck as Buck
from .tf import TransferFunctionPlant as TransferFunctionPlant

PLANTS: dict[str, type[AbstractPlant]] = {
    "boost": BoostAveraged,
    "boost_switched": BoostSwitched,
    "buck": Buck,
    "tf": TransferFunctionPlant,
}
