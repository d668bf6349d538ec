"""Plots and the performance report of a design run (reads the run folder only)."""

from typing import TYPE_CHECKING

from .._lazy import lazy_names as _lazy_names

if TYPE_CHECKING:
    from .build import build_report as build_report

#: the report's builder imports matplotlib (~2 s): imported when asked for, so that
#: importing a plot helper (:mod:`.plots`, re-exported by ``gencontrol_jax.analysis``)
#: in a worker costs no figure machinery
_LAZY = {"build_report": ".build"}
__getattr__, __dir__ = _lazy_names(__name__, _LAZY)
__all__ = ["build_report"]
