"""Linear plants given as a transfer function ``G(s) = gain * num(s) / den(s) * exp(-delay s)``.

The rational part is realised as a state-space model (controllable canonical form,
then diagonally balanced in float64 so that orders up to 6 with spread poles stay
well conditioned in float32) and simulated by the same machinery as every other
plant: ``dx/dt = A x + B (u + d)``, ``y = C x + D (u + d)`` with ``d`` the exogenous
``input_disturbance``. The dead time is applied *exactly* by the simulator as a buffer
of past control periods (see :meth:`AbstractPlant.input_delay`); no Pade approximation.

For a proper (not strictly proper) plant the output sees the held input directly; the
input applied during the last period is kept as an extra state (``latch``) so the
sample at a period boundary is ``y = C x + D u_held`` and there is no algebraic loop.
"""

from collections.abc import Sequence
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_finite, concrete
from ._base import Exogenous, Measurement, Physics, PlantCase, array_field
from ._families import AbstractLTI

MAX_ORDER = 6
# the default actuator range: this many times the steady input the reference needs,
# and never narrower than +-AUTO_FLOOR
AUTO_HEADROOM = 10.0
AUTO_FLOOR = 100.0


def auto_input_limits(num, den, gain=1.0, reference=1.0) -> tuple[float, float]:
    """The default input limits of a transfer-function plant for a reference:
    ``+-max(AUTO_FLOOR, AUTO_HEADROOM |reference / G(0)|)`` (``+-AUTO_FLOOR`` for an
    integrating plant, whose steady input is 0), so the steady input the reference
    needs always lies well inside them."""
    num_c, den_c = _coefficients("num", num), _coefficients("den", den)
    g = float(np.max(np.abs(np.ravel(np.asarray(gain, float)))))
    k0 = np.inf if den_c[-1] == 0 else g * num_c[-1] / den_c[-1]
    need = abs(float(np.max(np.abs(reference))) / k0) if k0 != 0 else 0.0
    half = max(AUTO_FLOOR, AUTO_HEADROOM * need)
    return (-half, half)


def _coefficients(name: str, coeffs) -> tuple[float, ...]:
    try:
        arr = np.atleast_1d(np.asarray(coeffs, dtype=float))
    except (TypeError, ValueError):
        raise ValueError(
            f"TransferFunctionPlant: {name} must be a list of numbers, got {coeffs!r}"
        ) from None
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"TransferFunctionPlant: {name} must be a non-empty 1-D list")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"TransferFunctionPlant: {name} must be finite, got {arr.tolist()}")
    nz = np.flatnonzero(arr)
    if nz.size == 0:
        raise ValueError(f"TransferFunctionPlant: {name} is identically zero")
    return tuple(float(v) for v in arr[nz[0] :])


def realise(num: Sequence[float], den: Sequence[float]):
    """Balanced controllable-canonical ``(A, B, C, D)`` (numpy float64) of ``num/den``."""
    num, den = np.asarray(num, float), np.asarray(den, float)
    n = den.size - 1
    a = den / den[0]
    b = np.concatenate([np.zeros(n + 1 - num.size), num / den[0]])
    d = b[0]
    c = b[1:] - d * a[1:]
    A = np.zeros((n, n))
    A[0, :] = -a[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = c[None, :]
    # balance the companion matrix together with B and C
    M = np.block([[A, B], [C, np.zeros((1, 1))]])
    from scipy.linalg import matrix_balance  # here: scipy costs a worker ~0.3 s to import

    _, (scale, _) = matrix_balance(M, permute=False, separate=True)
    T = scale[:n]
    A = A * T[None, :] / T[:, None]
    B = B / T[:, None]
    C = C * T[None, :]
    return A, B, C, float(d)


class TransferFunctionPlant(AbstractLTI):
    """A SISO LTI plant ``gain * num(s)/den(s) * exp(-delay s)``, order 1 to 6.

    **Arguments:**

    - ``num``, ``den``: polynomial coefficients in descending powers of ``s``
      (``den = [1, 3, 2]`` is ``s^2 + 3 s + 2``); proper, ``len(num) <= len(den)``.
      Stable and unstable denominators are both allowed.
    - ``delay``: input dead time in seconds (``>= 0``).
    - ``gain``: a scalar multiplier (a tunable/batchable array, so an uncertainty
      batch can scale it).
    - ``input_limits``: actuator limits ``(low, high)`` on the control input;
      ``"none"`` for a linear study without an actuator limit; ``"auto"`` (default)
      derives them from the DC gain for a unit reference, :func:`auto_input_limits`
      (a config derives them for its own reference).

    Example::

        plant = TransferFunctionPlant(num=[2.0], den=[1.0, 3.0, 2.0], delay=0.1)
        scenario = step_scenario(plant)   # unit reference step, period from the poles
    """

    default_case: ClassVar[PlantCase] = PlantCase(
        parameters={"num": [2.0], "den": [1.0, 3.0, 2.0], "delay": 0.0},
        scenario={"reference": 1.0},
        note="G(s) = 2 / (s^2 + 3 s + 2), a unit step",
    )

    num: tuple[float, ...] = eqx.field(static=True)
    den: tuple[float, ...] = eqx.field(static=True)
    delay: float = eqx.field(static=True)
    input_limits: tuple[float, float] = eqx.field(static=True)
    gain: jax.Array = array_field()
    A: jax.Array
    B: jax.Array
    C: jax.Array
    D: jax.Array

    exogenous_names = ("input_disturbance",)
    input_name = "input"
    output_name = "output"
    current_label = "held input (feedthrough plants; else 0)"

    def __init__(self, num, den, delay: float = 0.0, gain=1.0, input_limits="auto"):
        num_c, den_c = _coefficients("num", num), _coefficients("den", den)
        order = len(den_c) - 1
        if not 1 <= order <= MAX_ORDER:
            raise ValueError(
                f"TransferFunctionPlant: the denominator order must be 1 to {MAX_ORDER}, "
                f"got {order} (den = {list(den_c)})"
            )
        if len(num_c) > len(den_c):
            raise ValueError(
                f"TransferFunctionPlant: improper transfer function (numerator order "
                f"{len(num_c) - 1} > denominator order {order}); it cannot be realised"
            )
        delay = float(delay)
        if not (np.isfinite(delay) and delay >= 0):
            raise ValueError(f"TransferFunctionPlant: delay must be >= 0 s, got {delay}")
        if input_limits is None or (isinstance(input_limits, str) and input_limits == "none"):
            input_limits = (-np.inf, np.inf)  # a linear study: no actuator limit
        elif isinstance(input_limits, str) and input_limits == "auto":
            input_limits = auto_input_limits(
                num_c, den_c, concrete(gain) if concrete(gain) is not None else 1.0
            )
        elif isinstance(input_limits, str):
            raise ValueError(
                'TransferFunctionPlant: input_limits must be [low, high], "auto" or "none", '
                f"got {input_limits!r}"
            )
        lo, hi = (float(v) for v in input_limits)
        if not (lo < 0 < hi) or np.isnan(lo) or np.isnan(hi):
            raise ValueError(
                "TransferFunctionPlant: input_limits must have low < 0 < high (or be "
                f'"none" for no actuator limit), got {input_limits}'
            )
        check_finite("TransferFunctionPlant", "gain", gain)
        g = concrete(gain)
        if g is not None and np.any(g == 0):
            raise ValueError("TransferFunctionPlant: gain must be nonzero")
        self.num, self.den, self.delay, self.input_limits = num_c, den_c, delay, (lo, hi)
        self.gain = gain
        A, B, C, D = realise(num_c, den_c)
        f = jnp.result_type(float)
        self.A, self.B = jnp.asarray(A, f), jnp.asarray(B[:, 0], f)
        self.C, self.D = jnp.asarray(C[0], f), jnp.asarray(D, f)

    # --- structure ---------------------------------------------------------------------

    @property
    def order(self) -> int:
        return len(self.den) - 1

    @property
    def feedthrough(self) -> bool:
        return len(self.num) == len(self.den)

    @property
    def state_names(self) -> tuple[str, ...]:
        names = tuple(f"x{i}" for i in range(self.order))
        return (*names, "u_held") if self.feedthrough else names

    def poles(self) -> np.ndarray:
        return np.roots(self.den)

    def zeros(self) -> np.ndarray:
        return np.roots(self.num) if len(self.num) > 1 else np.zeros(0)

    def dc_gain(self) -> float:
        """``G(0)`` (``inf`` with a pole at the origin, 0 with a zero there)."""
        g = float(np.ravel(concrete(self.gain))[0])
        if self.den[-1] == 0:
            return np.inf
        return g * self.num[-1] / self.den[-1]

    def feedback_sign(self) -> float:
        """The sign a negative-feedback gain must carry to stabilise the plant.

        The sign of the low-frequency asymptote ``c s^k`` (the DC gain if finite),
        flipped once per right-half-plane pole: for a stable plant the DC sign (so the
        integral acts the right way), for ``K / (tau s - 1)`` the high-frequency sign.
        """
        g = float(np.ravel(concrete(self.gain))[0])
        n_low = next(c for c in reversed(self.num) if c != 0)
        d_low = next(c for c in reversed(self.den) if c != 0)
        flips = int(np.sum(self.poles().real > 0))
        return float(np.sign(g * n_low / d_low) * (-1.0) ** flips)

    def characteristic_frequency(self) -> float:
        """Geometric mean of the nonzero pole/zero magnitudes and ``1/delay`` (rad/s)."""
        mags = [abs(p) for p in self.poles() if abs(p) > 1e-12]
        mags += [abs(z) for z in self.zeros() if abs(z) > 1e-12]
        if self.delay > 0:
            mags.append(1.0 / self.delay)
        return float(np.exp(np.mean(np.log(mags)))) if mags else 1.0

    def fastest_frequency(self) -> float:
        mags = [abs(p) for p in self.poles()] + [abs(z) for z in self.zeros()]
        mags = [m for m in mags if m > 1e-12]
        return max(mags) if mags else self.characteristic_frequency()

    def suggested_period(self) -> float:
        """A control period from the fastest dynamics: ``0.05 / max |pole or zero|``.

        With a dead time the period is shortened so the delay is a whole number of
        periods (the buffer is then exact without a fractional split).
        """
        dt = 0.05 / self.fastest_frequency()
        if self.delay > 0:
            dt = self.delay / np.ceil(self.delay / dt)
        return float(dt)

    def frequency_response(self, w) -> np.ndarray:
        """``G(j w)`` in numpy (float64), delay included."""
        s = 1j * np.asarray(w, dtype=float)
        g = float(np.ravel(concrete(self.gain))[0])
        return g * np.polyval(self.num, s) / np.polyval(self.den, s) * np.exp(-self.delay * s)

    # --- AbstractPlant -----------------------------------------------------------------

    def derivative(self, x, v, w):
        u = v + w["input_disturbance"]
        dx = self.A @ x[: self.order] + self.B * u
        return jnp.concatenate([dx, jnp.zeros(1, x.dtype)]) if self.feedthrough else dx

    def segments(self, u, dt):
        return ((jnp.asarray(dt, dtype=jnp.result_type(float)), u),)

    def latch(self, x, u):
        return x.at[-1].set(u) if self.feedthrough else x

    def measure(self, x: jax.Array, w: Exogenous) -> Measurement:
        y = jnp.dot(self.C, x[: self.order])
        if self.feedthrough:
            y = y + self.D * (x[-1] + w["input_disturbance"])
        return {"y": self.gain * y}

    def current(self, x):
        return x[-1] if self.feedthrough else jnp.zeros_like(x[0])

    def input_bounds(self):
        return self.input_limits

    def input_delay(self) -> float:
        return self.delay

    def rest_state(self, w):
        z = jnp.zeros_like(w["input_disturbance"])
        return jnp.stack([z] * len(self.state_names))

    def check_operating_point(self, reference, w):
        ref = concrete(reference)
        if ref is None:
            return
        k0 = self.dc_gain()
        if k0 == 0 and np.any(ref != 0):
            raise ValueError(
                f"TransferFunctionPlant: the plant has a zero at s = 0 (DC gain 0), so no "
                f"constant input holds the output at the reference {np.max(ref):g}"
            )
        if np.isfinite(k0):
            u_needed = ref / k0
            lo, hi = self.input_limits
            if np.any(u_needed <= lo) or np.any(u_needed >= hi):
                need = float(np.max(np.abs(u_needed)))
                raise ValueError(
                    f"TransferFunctionPlant: reaching the reference {np.max(np.abs(ref)):g} "
                    f"needs a steady input {need:g} (DC gain {k0:g}), outside the input "
                    f"limits {self.input_limits}; widen them (e.g. input_limits = "
                    f'[{-3 * need:.3g}, {3 * need:.3g}]) or set input_limits = "none" for a '
                    "linear study without an actuator limit"
                )

    def design_values(self) -> dict[str, float]:
        w0 = self.characteristic_frequency()
        mag = float(np.abs(self.frequency_response(w0)))
        k0 = self.dc_gain()
        return {
            "plant_gain_at_w0": mag,
            "plant_sign": self.feedback_sign(),
            # steady input per unit of output (1 / |G(j w0)| for an integrating plant)
            "input_per_output": 1.0 / abs(k0) if np.isfinite(k0) and k0 != 0 else 1.0 / mag,
            "w0": w0,
            "delay": self.delay,
            "unstable_poles": float(np.sum(self.poles().real > 0)),
            "input_min": self.input_limits[0],
            "input_max": self.input_limits[1],
        }

    def physics(self) -> Physics:
        delay = f" exp(-{self.delay:g} s)" if self.delay else ""
        return Physics(
            equations=(
                f"Y(s) = G(s){delay} (U(s) + D(s)),   {self.describe()}",
                "realised in controllable canonical form: dx/dt = A x + B (u + d), "
                "y = k (C x + D (u + d))",
            ),
            states={f"x{i + 1}": ("", "canonical state") for i in range(self.order)},
            measurements={"y": ("", "the plant output")},
            input=(
                "input",
                "",
                f"saturated to [{self.input_limits[0]:g}, {self.input_limits[1]:g}]",
            ),
            exogenous={"input_disturbance": ("", "d, added to the input")},
            notes=("The dead time, if any, delays the input exactly (a buffer).",),
        )

    def describe(self) -> str:
        def poly(c):
            n = len(c) - 1
            terms = []
            for i, a in enumerate(c):
                p = n - i
                terms.append(f"{a:g}" + ("" if p == 0 else " s" if p == 1 else f" s^{p}"))
            return " + ".join(terms)

        g = float(np.ravel(concrete(self.gain))[0])
        text = f"TransferFunctionPlant: G(s) = {g:g} ({poly(self.num)}) / ({poly(self.den)})"
        if self.delay:
            text += f" exp(-{self.delay:g} s)"
        poles = ", ".join(f"{p:.3g}" for p in self.poles())
        return text + f"; poles {poles}; input limits {self.input_limits}"
