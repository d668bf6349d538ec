"""Code generation: the traced controller as dependency-free C99, and its cost.

``generate_c`` / ``export_c`` print a tuned controller as a ``<name>.h`` / ``<name>.c``
pair; ``controller_cost`` counts its operations per control period and its state size.
Both trace the controller in this process; ``gencontrol export RUN --c DIR`` exports a
run folder's best design by tracing it in a worker (its source is untrusted).
"""

from .c import PRECISIONS as PRECISIONS
from .c import CCode as CCode
from .c import export_c as export_c
from .c import generate_c as generate_c
from .cost import ControllerCost as ControllerCost
from .cost import controller_cost as controller_cost
from .scalar import COVERED as COVERED
from .scalar import UnsupportedPrimitive as UnsupportedPrimitive
from .trace import measurement_names as measurement_names
