"""Lower level: parameter search for one controller structure."""

from .problem import Evaluation as Evaluation
from .problem import Problem as Problem
from .problem import evaluate as evaluate
from .problem import evaluate_nominal_and_batch as evaluate_nominal_and_batch
from .pso import PolishResult as PolishResult
from .pso import PSOSettings as PSOSettings
from .pso import TuneResult as TuneResult
from .pso import swarm_cost as swarm_cost
from .pso import tune as tune
from .space import ParameterSpace as ParameterSpace
