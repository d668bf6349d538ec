"""Bode and Nyquist plots of a :class:`~gencontrol_jax.analysis.LoopAnalysis`."""

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..analysis.linear import LoopAnalysis


def plot_bode(analysis: "LoopAnalysis", ax=None):
    """Bode plot of the loop gain with the margins marked (two stacked axes)."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    w, loop = analysis.frequencies, analysis.loop_gain
    ax[0].semilogx(w, 20 * np.log10(np.abs(loop)), color="C0")
    ax[0].axhline(0.0, color="0.6", lw=0.8)
    ax[0].set_ylabel("|L| (dB)")
    phase = np.degrees(np.unwrap(np.angle(loop)))
    phase = phase - 360.0 * np.ceil(phase[0] / 360.0)  # start in (-360, 0]: -180 is the line
    ax[1].semilogx(w, phase, color="C0")
    ax[1].axhline(-180.0, color="0.6", lw=0.8)
    for k in range(-3, 2):
        if phase.min() < -180 + 360 * k < phase.max() and k:
            ax[1].axhline(-180.0 + 360 * k, color="0.85", lw=0.8)
    ax[1].set_ylim(max(phase.min(), -540.0) - 10.0, phase.max() + 10.0)
    ax[1].set_ylabel("angle L (deg)")
    ax[1].set_xlabel("frequency (rad/s)")
    if np.isfinite(analysis.gain_crossover):
        for a in ax:
            a.axvline(analysis.gain_crossover, color="C2", ls="--", lw=0.8)
    if np.isfinite(analysis.phase_crossover):
        for a in ax:
            a.axvline(analysis.phase_crossover, color="C3", ls=":", lw=0.8)
    ax[0].set_title(
        f"PM {analysis.phase_margin:.1f} deg at {analysis.gain_crossover:.3g} rad/s, "
        f"GM {analysis.gain_margin_db:.1f} dB"
    )
    return ax


def plot_nyquist(analysis: "LoopAnalysis", ax=None):
    """Nyquist plot of the loop gain (positive and mirrored negative frequencies)."""
    import matplotlib.pyplot as plt

    if ax is None:
        _, ax = plt.subplots(figsize=(5, 5))
    loop = analysis.loop_gain
    far = np.abs(loop) > 50.0
    loop = np.where(far, loop / np.abs(loop) * 50.0, loop)
    ax.plot(loop.real, loop.imag, color="C0", label="L(e^{jwT}), w > 0")
    ax.plot(loop.real, -loop.imag, color="C0", ls="--", lw=0.8, label="w < 0")
    ax.plot([-1], [0], "r+", ms=12, label="-1")
    th = np.linspace(0, 2 * np.pi, 200)
    ax.plot(np.cos(th), np.sin(th), color="0.8", lw=0.8)
    ms = analysis.sensitivity_peak
    ax.plot(
        -1 + np.cos(th) / ms,
        np.sin(th) / ms,
        color="C3",
        lw=0.8,
        ls=":",
        label=f"1/Ms = {1 / ms:.2f}",
    )
    lim = 2.5  # the region around -1 that the margins are about
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("Re L")
    ax.set_ylabel("Im L")
    ax.legend(loc="lower right", fontsize=8)
    return ax
