"""Host-side linear analysis of a closed loop (reports, notebooks, tests): the
jittable linearisation of :mod:`gencontrol_jax.analysis.linearise`, refined on the host
in float64 into margins, poles and the frequency response (:func:`analyse`). The
conventions are those of :mod:`~gencontrol_jax.analysis.linearise`; Bode and Nyquist
plots live in :mod:`gencontrol_jax.report.plots`."""

from dataclasses import dataclass, field

import jax
import numpy as np

from .. import _program_cache as program_cache
from ..controllers import AbstractController
from ..integrators import RK4, AbstractIntegrator
from ..plants import AbstractPlant
from ..scenario import Scenario
from .linearise import (
    OperatingPoint,
    frequency_grid,
    linearise,
    operating_point,
)

# --- host-side analysis (reports, notebooks, tests) --------------------------------------


@dataclass
class LoopAnalysis:
    """The linear analysis of one loop, refined on the host in float64."""

    dt: float
    poles_z: np.ndarray
    poles_s: np.ndarray
    stable: bool
    phase_margin: float
    gain_margin_db: float
    gain_crossover: float
    phase_crossover: float
    sensitivity_peak: float
    bandwidth: float
    frequencies: np.ndarray = field(repr=False)
    loop_gain: np.ndarray = field(repr=False)
    closed_loop: np.ndarray = field(repr=False)
    operating_point: dict = field(default_factory=dict)
    measurement_names: tuple[str, ...] = ()
    set_aside: tuple[str, ...] = ()  # states with a pole at z = 1 outside the loop

    @property
    def stability_text(self) -> str:
        """``"yes"`` / ``"NO"``, with the poles set aside named."""
        text = "yes" if self.stable else "NO"
        if self.set_aside:
            text += (
                f" (apart from {len(self.set_aside)} pole(s) at z = 1 of "
                + ", ".join(self.set_aside)
                + ": integral or adaptation states the loop does not feed back at this "
                "operating point, or held constants)"
            )
        return text

    @property
    def max_pole_real(self) -> float:
        return float(np.max(self.poles_s.real)) if self.poles_s.size else -np.inf

    def summary(self) -> dict[str, float]:
        return {
            "phase_margin_deg": self.phase_margin,
            "gain_margin_db": self.gain_margin_db,
            "gain_crossover_rad_s": self.gain_crossover,
            "phase_crossover_rad_s": self.phase_crossover,
            "sensitivity_peak": self.sensitivity_peak,
            "bandwidth_rad_s": self.bandwidth,
            "max_pole_real_1_s": self.max_pole_real,
            "stable": self.stable,
        }


@program_cache.jit
def _op_jit(plant, controller, scenario, integrator, delay: bool):
    # (positional: the program cache keys positional calls; a worker running the
    # report's analysis loads both programs instead of tracing them)
    return operating_point(plant, controller, scenario, integrator=integrator, delay=delay)


@program_cache.jit
def _linearise_jit(plant, controller, op, dt: float, integrator, delay: bool):
    return linearise(plant, controller, op, dt, integrator=integrator, delay=delay)


def analyse(
    plant: AbstractPlant,
    controller: AbstractController,
    scenario: Scenario,
    *,
    op: OperatingPoint | None = None,
    integrator: AbstractIntegrator = RK4(),
    delay: bool = False,
    n_frequencies: int = 4000,
) -> LoopAnalysis:
    """Linearise the loop at ``op`` (default: the end of ``scenario``) and analyse it.

    Crossings found on a dense grid are refined with Brent's method on the exact
    float64 frequency response of the linearised loop.
    """
    from scipy.optimize import brentq

    if op is None:
        op = _op_jit(plant, controller, scenario, integrator, delay)
    lin = _linearise_jit(plant, controller, op, scenario.control_period, integrator, delay)
    lin64 = jax.tree.map(lambda a: np.asarray(a, dtype=np.float64), lin)

    def loop_at(w):
        return lin64.response(np.atleast_1d(np.asarray(w, float)), xp=np)[0]

    w = frequency_grid(lin.dt, n_frequencies, decades=6.0)
    loop, t_ry = lin64.response(w, xp=np)
    # gain crossovers
    mag1 = np.abs(loop) - 1.0
    idx = np.flatnonzero(np.sign(mag1[:-1]) != np.sign(mag1[1:]))
    wc = np.array([brentq(lambda v: np.abs(loop_at(v)[0]) - 1.0, w[i], w[i + 1]) for i in idx])
    pm = np.remainder(np.angle(loop_at(wc), deg=True), 360.0) - 180.0 if wc.size else np.zeros(0)
    # crossings of the negative real axis (and the Nyquist frequency if L is negative there)
    im = loop.imag
    idx = np.flatnonzero((np.sign(im[:-1]) != np.sign(im[1:])) & (im[:-1] != 0))
    w180 = np.array([brentq(lambda v: loop_at(v)[0].imag, w[i], w[i + 1]) for i in idx])
    nyq = np.pi / lin.dt
    w180 = np.append(w180, nyq) if loop_at(nyq)[0].real < 0 else w180
    l180 = loop_at(w180) if w180.size else np.zeros(0, complex)
    keep = l180.real < 0
    w180, l180 = w180[keep], l180[keep]
    with np.errstate(divide="ignore"):
        gm = -20.0 * np.log10(np.abs(l180))
    i_pm = int(np.argmin(np.abs(pm))) if pm.size else None
    i_gm = int(np.argmin(np.abs(gm))) if gm.size else None
    a_cl = np.asarray(lin64.closed_loop_matrix(xp=np))
    aside = lin64.decoupled_states()
    keep = np.setdiff1d(np.arange(a_cl.shape[0]), aside)
    a_cl = a_cl[np.ix_(keep, keep)]
    poles_z = np.linalg.eigvals(a_cl) if a_cl.size else np.zeros(0, complex)
    n_x, n_s = lin64.phi.shape[0], lin64.a_s.shape[0]
    n_u = a_cl.shape[0] + len(aside) - n_x - n_s
    names = [
        f"plant state {i}"
        if i < n_x
        else f"input buffer {i - n_x}"
        if i < n_x + n_u
        else f"controller state {i - n_x - n_u}"
        for i in aside
    ]
    zero = np.abs(poles_z) == 0  # delay-buffer and dead-beat poles: s = -inf
    poles_s = np.full(poles_z.shape, -np.inf + 0j)
    poles_s[~zero] = np.log(poles_z[~zero].astype(complex)) / lin.dt
    tmag = np.abs(t_ry)
    below = np.flatnonzero(tmag < tmag[0] / np.sqrt(2.0))
    return LoopAnalysis(
        dt=lin.dt,
        poles_z=poles_z,
        poles_s=poles_s,
        stable=bool(np.all(np.abs(poles_z) < 1.0)),
        phase_margin=float(pm[i_pm]) if i_pm is not None else np.inf,
        gain_margin_db=float(gm[i_gm]) if i_gm is not None else np.inf,
        gain_crossover=float(wc[i_pm]) if i_pm is not None else np.nan,
        phase_crossover=float(w180[i_gm]) if i_gm is not None else np.nan,
        sensitivity_peak=float(np.max(np.abs(1.0 / (1.0 + loop)))),
        bandwidth=float(w[below[0]]) if below.size else np.inf,
        frequencies=w,
        loop_gain=loop,
        closed_loop=t_ry,
        operating_point={
            "x": np.asarray(op.x).tolist(),
            "u": float(op.u),
            "reference": float(op.reference),
        },
        measurement_names=lin.measurement_names,
        set_aside=tuple(names),
    )
