"""Linear analysis of a designed loop: the jittable linearisation and loop figures
(:mod:`.linearise`), the host-side analysis (:mod:`.linear`); Bode and Nyquist plots
are re-exported from :mod:`gencontrol_jax.report.plots`."""

from ..report.plots import plot_bode as plot_bode
from ..report.plots import plot_nyquist as plot_nyquist
from .linear import LoopAnalysis as LoopAnalysis
from .linear import analyse as analyse
from .linearise import LinearLoop as LinearLoop
from .linearise import LoopFigures as LoopFigures
from .linearise import OperatingPoint as OperatingPoint
from .linearise import frequency_grid as frequency_grid
from .linearise import linearise as linearise
from .linearise import loop_figures as loop_figures
from .linearise import operating_point as operating_point
from .linearise import spectral_radius as spectral_radius
