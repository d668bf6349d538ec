"""Linear analysis of a designed loop: linearisation, margins, poles, Bode and Nyquist."""

from .linear import LinearLoop as LinearLoop
from .linear import LoopAnalysis as LoopAnalysis
from .linear import LoopFigures as LoopFigures
from .linear import OperatingPoint as OperatingPoint
from .linear import analyse as analyse
from .linear import frequency_grid as frequency_grid
from .linear import linearise as linearise
from .linear import loop_figures as loop_figures
from .linear import operating_point as operating_point
from .linear import plot_bode as plot_bode
from .linear import plot_nyquist as plot_nyquist
from .linear import spectral_radius as spectral_radius
