"""Plots and the performance report of a design run (reads the run folder only)."""

from .build import build_report as build_report
