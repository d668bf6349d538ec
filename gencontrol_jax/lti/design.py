"""A designer for linear plants: continuous specs judged on the continuous loop.

:func:`design_linear` designs ``u = C(s) (r - y)`` for a
:class:`~gencontrol_jax.plants.TransferFunctionPlant` against a :class:`LinearSpec`
(phase and gain margin, a settling-time window, overshoot, steady-state error, ``Ms``,
peak input): for each structure of a ladder (PI, PI with a notch where the plant has a
lightly damped resonance, PI-lead, PID with roll-off, double lead), analytic starting
points from the spec (a crossover from the settling window, at least twice any unstable
pole; PI zero and lead placement for the required phase, a notch on the resonance) seed
an evosax PSO whose whole swarm is scored in one jitted call by the exact continuous
figures of :mod:`gencontrol_jax.lti.figures` (float64). The target is robust: the swarm
maximises the smallest normalised slack over all limits (the middle of a settling
window, not its edge). The ladder stops at the first structure whose smallest slack
reaches ``settings.target_slack``; otherwise the best over the ladder is returned.

The discrete implementation (Tustin ``C(z)`` at a period with ``w dt <= 0.1`` for the
crossover and any notch frequency ``w``, the
plant with a zero-order hold and its dead time as whole samples) is verified
separately and reported with the phase margin it loses.
"""

import math
import time
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..controllers import PI, DoubleLead, LeadLag, PIDRolloff, PINotch
from ..controllers.base import AbstractContinuous
from ..tuning.pso import minimize
from ..tuning.space import ParameterSpace
from .figures import LoopData, controller_figures
from .systems import PlantModel, closed_loop, realise, series

LADDER: tuple[type[AbstractContinuous], ...] = (PI, LeadLag, PIDRolloff, DoubleLead)
# a pole pair with less damping than this is a resonance the notch structure is for
RESONANCE_DAMPING = 0.3


def resonances(model: PlantModel, damping: float = RESONANCE_DAMPING) -> list[tuple[float, float]]:
    """``(wn, zeta)`` of the plant's lightly damped pole pairs (``0 <= zeta < damping``,
    undamped ones included), most lightly damped first."""
    out = []
    for p in model.poles():
        # stable or undamped (Re p = 0 up to rounding: the sharpest resonance of all)
        if p.imag > 0 and p.real <= 1e-12 * abs(p):
            wn = abs(p)
            out.append((float(wn), max(float(-p.real / wn), 0.0)))
    return sorted((r for r in out if r[1] < damping), key=lambda r: r[1])


def ladder_for(model: PlantModel) -> tuple[type[AbstractContinuous], ...]:
    """The default ladder for a plant: :data:`LADDER`, with the PI-notch after the PI
    when the plant has a resonance (:func:`resonances`)."""
    if not resonances(model):
        return LADDER
    return (PI, PINotch, *LADDER[1:])


def _positive(name, value, allow_zero=False):
    if value is None:
        return None
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"LinearSpec: {name} must be a positive number, got {value!r}")
    return v


@dataclass(frozen=True)
class LinearSpec:
    """Limits on the continuous loop ``u = C(s) (r - y)`` for a unit reference step.

    ``settling_time`` is a maximum (s) or a window ``(low, high)``; ``overshoot`` and
    ``steady_state_error`` are fractions (``0.05`` is 5 %), ``phase_margin`` in degrees,
    ``gain_margin`` in dB, ``ms`` the sensitivity peak, ``peak_input`` a bound on
    ``|u(t)|`` over the step. ``band`` is the settling band (fraction of the final value).
    """

    phase_margin: float | None = None
    settling_time: float | tuple[float, float] | None = None
    overshoot: float | None = None
    steady_state_error: float | None = None
    gain_margin: float | None = None
    ms: float | None = None
    peak_input: float | None = None
    band: float = 0.02

    def __post_init__(self):
        _positive("phase_margin", self.phase_margin, allow_zero=True)
        _positive("overshoot", self.overshoot, allow_zero=True)
        _positive("steady_state_error", self.steady_state_error, allow_zero=True)
        _positive("gain_margin", self.gain_margin, allow_zero=True)
        _positive("peak_input", self.peak_input)
        if self.ms is not None and not float(self.ms) > 1.0:
            raise ValueError(f"LinearSpec: ms must be > 1, got {self.ms!r}")
        if not 0 < self.band < 1:
            raise ValueError(f"LinearSpec: band must lie in (0, 1), got {self.band!r}")
        lo, hi = self.settling_window
        if hi is not None and not (hi > 0 and (lo is None or 0 < lo < hi)):
            raise ValueError(
                f"LinearSpec: settling_time must be > 0 s or a window (low, high) with "
                f"0 < low < high, got {self.settling_time!r}"
            )

    @property
    def settling_window(self) -> tuple[float | None, float | None]:
        ts = self.settling_time
        if ts is None:
            return None, None
        if isinstance(ts, (tuple, list)):
            if len(ts) != 2:
                raise ValueError(f"LinearSpec: settling_time window needs two values, got {ts!r}")
            return float(ts[0]), float(ts[1])
        return None, float(ts)

    def limits(self) -> "Limits":
        lo, hi = self.settling_window
        inf = np.inf
        f = jnp.result_type(float)

        def a(v):
            return jnp.asarray(v, f)

        return Limits(
            pm_min=a(-inf if self.phase_margin is None else self.phase_margin),
            ts_lo=a(0.0 if lo is None else lo),
            ts_hi=a(inf if hi is None else hi),
            os_max=a(inf if self.overshoot is None else self.overshoot),
            sse_max=a(inf if self.steady_state_error is None else self.steady_state_error),
            gm_min_db=a(-inf if self.gain_margin is None else self.gain_margin),
            ms_max=a(inf if self.ms is None else self.ms),
            u_max=a(inf if self.peak_input is None else self.peak_input),
        )

    def checks(self, fig: dict) -> list["Check"]:
        """Every limit of the spec against the figures ``fig`` (a ``Figures.summary()``)."""
        out = [Check("stability", fig["abscissa"], "< 0 (max Re pole, 1/s)", bool(fig["stable"]))]
        if self.phase_margin is not None:
            pm = fig["phase_margin"]
            out.append(
                Check("phase_margin", pm, f">= {self.phase_margin:g} deg", pm >= self.phase_margin)
            )
        lo, hi = self.settling_window
        if hi is not None:
            ts = fig["settling_time"]
            text = f"in [{lo:g}, {hi:g}] s" if lo is not None else f"<= {hi:g} s"
            out.append(Check("settling_time", ts, text, (lo is None or ts >= lo) and ts <= hi))
        if self.overshoot is not None:
            v = fig["overshoot"]
            out.append(Check("overshoot", v, f"<= {100 * self.overshoot:g} %", v <= self.overshoot))
        if self.steady_state_error is not None:
            v = fig["steady_state_error"]
            out.append(
                Check(
                    "steady_state_error",
                    v,
                    f"<= {100 * self.steady_state_error:g} %",
                    v <= self.steady_state_error,
                )
            )
        if self.gain_margin is not None:
            v = 20 * math.log10(fig["gain_margin"]) if fig["gain_margin"] > 0 else -np.inf
            out.append(
                Check("gain_margin", v, f">= {self.gain_margin:g} dB", v >= self.gain_margin)
            )
        if self.ms is not None:
            out.append(Check("ms", fig["ms"], f"<= {self.ms:g}", fig["ms"] <= self.ms))
        if self.peak_input is not None:
            v = fig["peak_input"]
            out.append(Check("peak_input", v, f"<= {self.peak_input:g}", v <= self.peak_input))
        return out


@dataclass(frozen=True)
class Check:
    name: str
    value: float
    limit: str
    passed: bool
    member: int = 0  # which plant of the batch (0: nominal) the value is from

    def text(self) -> str:
        mark = "ok  " if self.passed else "FAIL"
        where = f" [plant {self.member}]" if self.member else ""
        return f"{mark} {self.name} = {self.value:.4g} (limit {self.limit}){where}"


def worst_checks(per_member: list[list[Check]], slack_rows: np.ndarray) -> list[Check]:
    """One check per limit over a batch: failed if any member fails, the value from
    the member with the smallest slack (``slack_rows``: ``(checks, members)``)."""
    out = []
    for i in range(len(per_member[0])):
        failing = [m for m, cs in enumerate(per_member) if not cs[i].passed]
        m = failing[0] if failing else int(np.argmin(slack_rows[i]))
        c = per_member[m][i]
        out.append(Check(c.name, c.value, c.limit, c.passed, m))
    return out


class Limits(eqx.Module):
    """The spec as arrays (absent limits as +-inf): one compile for every spec."""

    pm_min: jax.Array
    ts_lo: jax.Array
    ts_hi: jax.Array
    os_max: jax.Array
    sse_max: jax.Array
    gm_min_db: jax.Array
    ms_max: jax.Array
    u_max: jax.Array


def slacks(fig, lim: Limits) -> jax.Array:
    """Normalised slack of every limit (``> 0``: met; 1 and above: comfortable)."""
    ts = jnp.maximum(fig.settle_proxy, 1e-30)
    log_lo = jnp.log(jnp.maximum(lim.ts_lo, 1e-30))
    log_hi = jnp.log(lim.ts_hi)
    window = lim.ts_lo > 0
    half = jnp.where(window, 0.5 * (log_hi - log_lo), jnp.log(2.0))
    s_ts = (
        jnp.where(
            window,
            jnp.minimum(jnp.log(ts) - log_lo, log_hi - jnp.log(ts)),
            log_hi - jnp.log(ts),
        )
        / half
    )
    s_ts = jnp.where(jnp.isinf(lim.ts_hi), 1.0, s_ts)
    gm_db = 20.0 * jnp.log10(jnp.maximum(fig.gain_margin, 1e-30))

    def rel(limit, margin, scale):  # an absent (infinite) limit is always comfortable
        return jnp.where(jnp.isinf(limit), 1.0, margin / scale)

    s = jnp.stack(
        [
            rel(lim.pm_min, fig.phase_margin - lim.pm_min, 15.0),
            s_ts,
            rel(lim.os_max, lim.os_max - fig.overshoot, jnp.maximum(lim.os_max, 0.02)),
            rel(lim.sse_max, lim.sse_max - fig.steady_state_error, jnp.maximum(lim.sse_max, 1e-3)),
            rel(lim.gm_min_db, gm_db - lim.gm_min_db, 6.0),
            rel(lim.ms_max, lim.ms_max - fig.ms, jnp.maximum(lim.ms_max - 1.0, 0.1)),
            rel(lim.u_max, lim.u_max - fig.peak_input, lim.u_max),
        ]
    )
    return jnp.where(jnp.isnan(s), -10.0, jnp.clip(s, -10.0, 1.0))


def cost(fig, lim: Limits, t_scale) -> jax.Array:
    """``-(min slack + 0.1 mean slack)`` for a stable loop; unstable loops cost more
    than any stable one, the more the further their rightmost pole."""
    s = slacks(fig, lim)  # (limits, members) for a batch of plants: the worst counts
    stable_cost = -(jnp.min(s) + 0.1 * jnp.mean(s))
    unstable = 12.0 + jnp.clip(jnp.max(fig.abscissa) * t_scale, 0.0, 10.0)
    out = jnp.where(jnp.all(fig.stable), stable_cost, unstable)
    return jnp.where(jnp.isfinite(out), out, 30.0)


def _member_figures(data, controller):
    """Figures of ``controller`` on every plant of the stacked ``data``."""
    return jax.vmap(lambda d: controller_figures(d, controller))(data)


_figures = eqx.filter_jit(_member_figures)


def _fitness(z_pop, args):
    space, template, data, lim, t_scale = args

    def one(z):
        return cost(_member_figures(data, space.decode(z, template)), lim, t_scale)

    return jax.vmap(one)(z_pop)


# --- analytic starting points --------------------------------------------------------------


def _wrap(deg):
    return (deg + 180.0) % 360.0 - 180.0


def _phase(model: PlantModel, sign: float, w: float) -> tuple[float, float]:
    """``(|G(jw)|, angle in deg)`` of ``sign G``, unwrapped from low frequency."""
    grid = np.logspace(np.log10(w) - 4, np.log10(w), 400)
    r = sign * model.response(grid)
    return float(np.abs(r[-1])), float(np.degrees(np.unwrap(np.angle(r)))[-1])


def _lead_alpha(phi_deg: float, sections: int = 1) -> float:
    phi = np.radians(np.clip(phi_deg / sections, 1.0, 70.0))
    return float((1 + np.sin(phi)) / (1 - np.sin(phi)))


def seeds(cls, model: PlantModel, sign: float, spec: LinearSpec, w0: float) -> list[dict]:
    """Gain dicts of ``cls`` for a few target crossovers (from the spec and the plant)."""
    lo, hi = spec.settling_window
    target = math.sqrt(lo * hi) if lo is not None else (0.5 * hi if hi is not None else 4.0 / w0)
    rhp = [p.real for p in model.poles() if p.real > 0]
    wcs = [k / target for k in (2.0, 4.0, 8.0)]
    if rhp:
        wcs += [k * max(rhp) for k in (2.0, 4.0)]
    pm = (spec.phase_margin or 45.0) + 8.0
    out = []
    for wc in wcs:
        mag, ang = _phase(model, sign, wc)
        if not (np.isfinite(mag) and mag > 0):
            continue
        if cls is PI:
            for ratio in (0.2, 0.5, 1.0, 3.0):  # PI zero below crossover .. nearly pure I
                wi = ratio * wc
                c = abs(1 + wi / (1j * wc))
                out.append({"kp": 1.0 / (mag * c), "wi": wi})
        elif cls is PINotch:
            # the notch's zeros on the resonance (its damping), poles well damped
            for wn, zeta in resonances(model)[:1]:
                for ratio in (0.2, 0.5, 1.0):
                    wi = ratio * wc
                    for zp in (0.5, 1.0):
                        jw = 1j * wc
                        notch = (jw**2 + 2 * zeta * wn * jw + wn**2) / (
                            jw**2 + 2 * zp * wn * jw + wn**2
                        )
                        c = abs((1 + wi / jw) * notch)
                        out.append(
                            {
                                "kp": 1.0 / (mag * c),
                                "wi": wi,
                                "wn": wn,
                                "zeta_z": max(zeta, 1e-3),
                                "zeta_p": zp,
                            }
                        )
        elif cls in (LeadLag, DoubleLead):
            wl = wc / 6.0
            need = _wrap(-180.0 + pm - (ang - np.degrees(np.arctan(wl / wc))))
            n = 2 if cls is DoubleLead else 1
            alpha = max(_lead_alpha(need, n), 1.01)
            wz = wc / math.sqrt(alpha)
            gain = (abs((1 + 1j * wc / wz) / (1 + 1j * wc / (alpha * wz)))) ** n * abs(
                1 + wl / (1j * wc)
            )
            k = 1.0 / (mag * gain)
            out.append({"k": k, "wz": wz, "alpha": alpha, "wl": wl})
        elif cls is PIDRolloff:
            wi, wr = wc / 6.0, 8.0 * wc
            need = _wrap(-180.0 + pm - ang) + 2 * np.degrees(np.arctan(wc / wr))
            x = math.tan(np.radians(np.clip(need, -60.0, 80.0))) + wi / wc
            wd = wc / max(x, 0.05)
            c = abs((1 + wi / (1j * wc) + 1j * wc / wd) / (1 + 1j * wc / wr) ** 2)
            out.append({"kp": 1.0 / (mag * c), "wi": wi, "wd": wd, "wr": wr})
    return out


# --- the discrete implementation -------------------------------------------------------------


def _light_pairs(controller, damping: float = RESONANCE_DAMPING) -> list[tuple[float, float]]:
    """``(wn, zeta)`` of the lightly damped zero and pole pairs of ``C(s)``."""
    out = []
    for coeffs in controller.feedback():
        for r in np.roots(np.trim_zeros(np.asarray(coeffs, float), "f")):
            if r.imag > 0 and abs(r) > 0 and -r.real / abs(r) < damping:
                out.append((float(abs(r)), float(-r.real / abs(r))))
    return out


def control_period(wc: float, delay: float, ratio: float = 0.1) -> float:
    """``ratio / wc``, shortened so the dead time is a whole number of periods."""
    dt = ratio / wc
    if delay > 0:
        dt = delay / math.ceil(delay / dt)
    return float(dt)


@dataclass(frozen=True)
class DiscreteCheck:
    """The sampled loop: Tustin ``C(z)``, the plant with a zero-order hold, the dead
    time as whole samples (float64 numpy)."""

    dt: float
    phase_margin: float
    gain_margin: float
    overshoot: float
    settling_time: float
    stable: bool
    steady_state_error: float

    def summary(self) -> dict:
        return dict(self.__dict__)


def discrete_check(
    model: PlantModel, controller: AbstractContinuous, dt: float, t_end: float, band: float = 0.02
) -> DiscreteCheck:
    from scipy.signal import cont2discrete

    g = realise(model.num, model.den, xp=np)
    ad, bd, cd, dd, _ = cont2discrete(
        (g[0], g[1][:, None], g[2][None, :], np.atleast_2d(g[3])), dt, method="zoh"
    )
    plant = (ad, bd[:, 0], cd[0], float(dd[0, 0]))
    m = round(model.delay / dt)
    if m:
        plant = series(realise(np.ones(1), np.r_[1.0, np.zeros(m)], xp=np), plant)
    tfs = controller.transfer_functions(dt)
    c_ss = realise(*tfs.c_z, xp=np)
    f_ss = realise(*tfs.f_z, xp=np)
    a, b, cy, dy, _, _ = closed_loop(plant, c_ss, f_ss, xp=np)
    rho = float(np.max(np.abs(np.linalg.eigvals(a)))) if a.size else 0.0
    n_steps = math.ceil(t_end / dt) + 1
    x = np.zeros(a.shape[0])
    y = np.empty(n_steps)
    for k in range(n_steps):
        y[k] = cy @ x + dy
        x = a @ x + b
    stable = rho < 1.0
    final = float(dy + cy @ np.linalg.solve(np.eye(a.shape[0]) - a, b)) if stable else np.nan
    # margins on the unit circle: L(z) = C(z) P(z) z^-m
    w = np.logspace(np.log10(1e-4 * np.pi / dt), np.log10(0.999 * np.pi / dt), 4000)
    z = np.exp(1j * w * dt)
    pa, pb, pc, pd = plant
    eye = np.eye(pa.shape[0])
    pz = np.array([pc @ np.linalg.solve(zk * eye - pa, pb) for zk in z]) + pd
    lz = np.polyval(tfs.c_z[0], z) / np.polyval(tfs.c_z[1], z) * pz
    pm, _, gm, _, _ = _margins_np(w, lz)
    if stable and abs(final) > 1e-9:
        out = np.flatnonzero(np.abs(y / final - 1) >= band)
        ts = (
            (out[-1] + 1) * dt
            if out.size and out[-1] + 1 < n_steps
            else (0.0 if not out.size else np.inf)
        )
        os_ = max(float(np.max(np.abs(y)) - abs(final)), 0.0) / abs(final)
    else:
        ts, os_ = np.inf, np.inf
    return DiscreteCheck(
        dt=dt,
        phase_margin=pm,
        gain_margin=gm,
        overshoot=os_,
        settling_time=float(ts),
        stable=stable,
        steady_state_error=abs(1 - final) if stable else np.inf,
    )


def _margins_np(w, lj):
    from .figures import margins

    return tuple(float(v) for v in margins(jnp.asarray(w), jnp.asarray(lj), jnp.ones_like(lj)))


# --- the designer ------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinearSettings:
    # None: the plant's default ladder (ladder_for: LADDER, a PI-notch if it resonates)
    structures: tuple[type[AbstractContinuous], ...] | None = None
    population: int = 48
    generations: int = 40
    seed: int = 0
    target_slack: float = 0.2
    period_ratio: float = 0.1  # wc dt of the discrete implementation
    # JAX's persistent compilation cache (the workers' shared one, see
    # gencontrol_jax.search.worker.compilation_cache_dir), unless this process set its own
    compilation_cache: bool = True


def _use_compilation_cache() -> None:
    from ..search.worker import compilation_cache_dir

    path = compilation_cache_dir()
    if path is None or jax.config.jax_compilation_cache_dir:
        return
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@dataclass(frozen=True)
class Attempt:
    structure: str
    cost: float
    min_slack: float
    met: bool
    wall_s: float


@dataclass
class LinearDesign:
    controller: AbstractContinuous
    figures: dict
    checks: list[Check]
    discrete: DiscreteCheck
    attempts: list[Attempt]
    wall_s: float
    spec: LinearSpec
    plant: object = field(repr=False)
    member_figures: list[dict] = field(default_factory=list, repr=False)
    discrete_member: int = 0  # the batch plant the (worst) discrete check is from

    @property
    def met(self) -> bool:
        return all(c.passed for c in self.checks)

    @property
    def structure(self) -> str:
        return type(self.controller).__name__

    def transfer_functions(self):
        return self.controller.transfer_functions(self.discrete.dt)

    @property
    def discrete_failures(self) -> list[Check]:
        """The spec's limits the discrete implementation misses (those it computes)."""
        d = self.discrete
        fig = {
            "abscissa": np.nan if d.stable else np.inf,
            "stable": d.stable,
            "phase_margin": d.phase_margin,
            "settling_time": d.settling_time,
            "overshoot": d.overshoot,
            "steady_state_error": d.steady_state_error,
            "gain_margin": d.gain_margin,
        }
        names = {"stability", *fig}
        return [
            c
            for c in self.spec.checks({**fig, "ms": np.nan, "peak_input": np.nan})
            if c.name in names and not c.passed
        ]

    @property
    def phase_margin_lost(self) -> float:
        """Continuous minus discrete phase margin, on the same plant of the batch."""
        figs = self.member_figures or [self.figures]
        return figs[self.discrete_member]["phase_margin"] - self.discrete.phase_margin

    def verdict(self) -> str:
        """ "spec met" only when the continuous loop meets every limit on every plant;
        a discrete implementation that misses a limit is said, never left out."""
        failed = [c for c in self.checks if not c.passed]
        if failed:
            return "spec not met: " + "; ".join(c.text()[5:] for c in failed)
        text = "spec met (continuous loop)"
        missed = self.discrete_failures
        if missed:
            text += (
                f"; its Tustin implementation at dt = {self.discrete.dt:.4g} s does not: "
                + "; ".join(c.text()[5:] for c in missed)
            )
        return text

    def as_dict(self) -> dict:
        """Everything a user keeps: verdict, checks, figures, transfer functions."""

        def clean(v):
            if isinstance(v, float | np.floating):
                return float(v) if np.isfinite(v) else str(v)
            return v

        return {
            "plant": self.plant.describe(),
            "spec": {k: clean(v) for k, v in self.spec.__dict__.items() if v is not None},
            "structure": self.structure,
            "met": self.met,
            "verdict": self.verdict(),
            "checks": [
                {
                    "name": c.name,
                    "value": clean(c.value),
                    "limit": c.limit,
                    "passed": c.passed,
                    "member": c.member,
                }
                for c in self.checks
            ],
            "figures": {k: clean(v) for k, v in self.figures.items()},
            "gains": {k: float(v) for k, v in self.controller.gains().items()},
            "transfer_functions": self.transfer_functions().as_dict(),
            "discrete": {k: clean(v) for k, v in self.discrete.summary().items()},
            "discrete_failures": [c.name for c in self.discrete_failures],
            "attempts": [a.__dict__ for a in self.attempts],
            "wall_s": self.wall_s,
        }

    def report(self) -> str:
        d = self.discrete
        lines = [
            f"{self.structure}: {self.verdict()}",
            *("  " + c.text() for c in self.checks),
            self.transfer_functions().text(),
            f"discrete implementation at dt = {d.dt:.4g} s: phase margin {d.phase_margin:.1f} deg "
            f"({self.phase_margin_lost:+.1f} deg lost), settling "
            f"{d.settling_time:.4g} s, overshoot {100 * d.overshoot:.2f} %, "
            f"{'stable' if d.stable else 'UNSTABLE'}",
        ]
        return "\n".join(lines)


def _frequency_range(model: PlantModel, spec: LinearSpec, w0: float):
    mags = [abs(p) for p in model.poles() if abs(p) > 1e-12]
    lo_t, hi_t = spec.settling_window
    if hi_t is not None:
        mags += [1.0 / hi_t, 1.0 / (lo_t or hi_t)]
    if model.delay:
        mags.append(1.0 / model.delay)
    mags = mags or [w0]
    return 1e-3 * min(mags), 1e3 * max(mags)


def split_batch(plant) -> list:
    """The plants of a batched :class:`~gencontrol_jax.plants.TransferFunctionPlant`
    (an uncertainty batch stacks its gain; nominal first), one plant per member."""
    gains = np.ravel(np.asarray(plant.gain))
    if gains.size == 1:
        return [plant]
    return [eqx.tree_at(lambda p: p.gain, plant, jnp.asarray(g)) for g in gains]


SLACK_ROWS = (
    "phase_margin",
    "settling_time",
    "overshoot",
    "steady_state_error",
    "gain_margin",
    "ms",
    "peak_input",
)


def problem_data(plant, spec: LinearSpec, sign: float, w0: float, members=None):
    """``(models, LoopData stacked over the members, t_end)`` for a plant (and the
    plants of its uncertainty batch, ``members``, nominal first) and a spec; grids from
    the nominal plant. Float64 if enabled."""
    members = list(members) if members else [plant]
    model0 = PlantModel.of(plant)
    w_min, w_max = _frequency_range(model0, spec, w0)
    pade_w = min(w_max, 10.0 / max(plant.delay, 1e-30))
    models = [PlantModel.of(m, w_max=pade_w) for m in members]
    _, hi = spec.settling_window
    slow = min((abs(p.real) for p in models[0].poles() if abs(p.real) > 1e-9), default=w0)
    t_end = 2.5 * hi if hi is not None else 10.0 / slow
    datas = [LoopData.build(m, t_end=t_end, w_min=w_min, w_max=w_max, sign=sign) for m in models]
    return models, jax.tree.map(lambda *v: jnp.stack(v), *datas), t_end


def with_gains(controller, gains: dict):
    """``controller`` with the gains in ``gains`` replaced (floating arrays)."""
    names = tuple(gains)
    return eqx.tree_at(
        lambda c: [getattr(c, n) for n in names],
        controller,
        [jnp.asarray(v, jnp.result_type(float)) for v in gains.values()],
    )


def design_linear(
    plant,
    spec: LinearSpec,
    settings: LinearSettings = LinearSettings(),
    progress=None,
    members=None,
) -> LinearDesign:
    """Design a linear controller for ``plant`` against ``spec`` (see the module doc).

    ``members``: the plants of an uncertainty batch (nominal first, e.g.
    :func:`split_batch` of a config's batch); every limit must then hold on each of
    them, and the swarm maximises the worst slack over all of them.
    """
    t_start = time.perf_counter()
    if settings.compilation_cache:
        _use_compilation_cache()
    nominal = plant.design_values()
    sign, w0 = float(nominal["plant_sign"]), float(nominal["w0"])
    with jax.enable_x64(True):
        models, data, t_end = problem_data(plant, spec, sign, w0, members)
        lim = spec.limits()
        key = jax.random.PRNGKey(settings.seed)
        best, attempts = None, []
        for cls in settings.structures or ladder_for(models[0]):
            t0 = time.perf_counter()
            real = cls.default(nominal)
            # scored with the sign folded into the plant and unit static fields: one
            # compile per structure for every plant and spec
            template = cls.default(
                {
                    **nominal,
                    "plant_gain_at_w0": 1.0,
                    "w0": 1.0,
                    "plant_sign": 1.0,
                    "input_min": -1.0,
                    "input_max": 1.0,
                }
            )
            space = ParameterSpace.of(real)
            z0 = [space.encode(with_gains(real, g)) for g in seeds(cls, models[0], sign, spec, w0)]
            z_first = jnp.stack(z0) if z0 else space.encode(real)[None]
            key, sub = jax.random.split(key)
            res = minimize(
                _fitness,
                (space, template, data, lim, jnp.asarray(t_end)),
                z_first,
                key=sub,
                population=settings.population,
                generations=settings.generations,
            )
            ctrl = space.decode(jnp.asarray(res.best), real)
            figs = _figures(data, space.decode(jnp.asarray(res.best), template))
            rows = np.asarray(slacks(figs, lim))
            stable = bool(np.all(np.asarray(figs.stable)))
            s = float(rows.min()) if stable else -np.inf
            summaries = [
                jax.tree.map(lambda v, i=i: v[i], figs).summary() for i in range(len(models))
            ]
            per_member = [spec.checks(f) for f in summaries]
            by_name = dict(zip(SLACK_ROWS, rows, strict=True))
            by_name["stability"] = -np.asarray(figs.abscissa)
            check_rows = np.stack([by_name[c.name] for c in per_member[0]])
            checks = worst_checks(per_member, check_rows)
            met = all(c.passed for c in checks)
            attempts.append(Attempt(cls.__name__, res.cost, s, met, time.perf_counter() - t0))
            if progress:
                progress(attempts[-1])
            if best is None or s > best[0]:
                best = (s, ctrl, summaries, checks)
            if met and s >= settings.target_slack:
                break
        _, ctrl, summaries, checks = best
        summ = summaries[0]
        wc = summ["crossover"] if np.isfinite(summ["crossover"]) else w0
        # a lightly damped controller pair (a notch) must be sampled as finely as the
        # crossover, or Tustin's frequency warping moves it off the resonance
        w_fast = max([wc, *(w for w, _ in _light_pairs(ctrl))])
        dt = control_period(w_fast, plant.delay, settings.period_ratio)
        discs = [discrete_check(m, ctrl, dt, t_end, spec.band) for m in models]
        worst = min(range(len(discs)), key=lambda i: (discs[i].stable, discs[i].phase_margin))
    # the gains in the default precision, as every other controller of the library
    ctrl = jax.tree.map(
        lambda v: jnp.asarray(v, jnp.result_type(float)) if eqx.is_array(v) else v, ctrl
    )
    return LinearDesign(
        controller=ctrl,
        figures=summ,
        checks=checks,
        discrete=discs[worst],
        discrete_member=worst,
        attempts=attempts,
        wall_s=time.perf_counter() - t_start,
        spec=spec,
        plant=plant,
        member_figures=summaries,
    )
