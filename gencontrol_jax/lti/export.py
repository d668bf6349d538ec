"""A linear controller's transfer functions, continuous and discrete, for other tools.

:class:`TransferFunctions` holds ``C(s)`` (feedback) and ``F(s)`` (setpoint filter) of
``u = C(s) (F(s) r - y)`` and, for a control period ``dt``, their Tustin (bilinear, no
prewarp) discretisations ``C(z)``, ``F(z)``: the discrete law the template's own
``__call__`` runs. Coefficients are descending powers of ``s`` (or ``z``), float64.
"""

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import polynomial as P


def _trim(num, den):
    num, den = np.atleast_1d(np.asarray(num, float)), np.atleast_1d(np.asarray(den, float))
    scale = den[0]
    return num / scale, den / scale


def tustin(num, den, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``H(z) = H(s)`` at ``s = (2 / dt) (z - 1) / (z + 1)`` (descending coefficients,
    denominator monic). ``H`` must be proper."""
    num, den = _trim(num, den)
    n = len(den) - 1
    if len(num) > n + 1:
        raise ValueError("tustin: improper transfer function")
    num = np.concatenate([np.zeros(n + 1 - len(num)), num])
    c = 2.0 / dt

    def mapped(coeffs):
        out = np.zeros(n + 1)
        for i, a in enumerate(coeffs):  # a s^(n - i) -> a c^(n-i) (z-1)^(n-i) (z+1)^i
            k = n - i
            term = P.polymul(P.polypow([-1.0, 1.0], k), P.polypow([1.0, 1.0], i))
            out = P.polyadd(out, a * c**k * term)
        return np.asarray(out, float)[::-1]  # ascending -> descending

    zn, zd = mapped(num), mapped(den)
    return zn / zd[0], zd / zd[0]


def _poly_text(c, var) -> str:
    n = len(c) - 1
    terms = []
    for i, a in enumerate(c):
        p = n - i
        terms.append(f"{a:.6g}" + ("" if p == 0 else f" {var}" if p == 1 else f" {var}^{p}"))
    return " + ".join(terms).replace("+ -", "- ")


@dataclass(frozen=True)
class TransferFunctions:
    """``C(s)``, ``F(s)`` and (with ``dt``) ``C(z)``, ``F(z)`` of a linear controller."""

    c: tuple[np.ndarray, np.ndarray]
    f: tuple[np.ndarray, np.ndarray]
    dt: float | None = None
    c_z: tuple[np.ndarray, np.ndarray] | None = None
    f_z: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def of(cls, c, f, dt: float | None = None) -> "TransferFunctions":
        c, f = _trim(*c), _trim(*f)
        if dt is None:
            return cls(c=c, f=f)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"transfer_functions: dt must be > 0 s, got {dt}")
        return cls(c=c, f=f, dt=float(dt), c_z=tustin(*c, dt), f_z=tustin(*f, dt))

    @property
    def one_dof(self) -> bool:
        """``F = 1``: a unity-feedback controller ``u = C (r - y)``."""
        num, den = self.f
        return len(num) == len(den) and np.allclose(num, den)

    def to_control(self):
        """``{"C": ..., "F": ...}`` as python-control ``TransferFunction`` objects
        (``"C_z"``, ``"F_z"`` too with a ``dt``). Needs python-control installed."""
        try:
            import control
        except ImportError:
            raise ImportError(
                "to_control() needs python-control: pip install 'control>=0.10'"
            ) from None
        out = {"C": control.tf(*self.c), "F": control.tf(*self.f)}
        if self.dt is not None:
            out["C_z"] = control.tf(*self.c_z, self.dt)
            out["F_z"] = control.tf(*self.f_z, self.dt)
        return out

    def text(self) -> str:
        lines = [f"C(s) = ({_poly_text(self.c[0], 's')}) / ({_poly_text(self.c[1], 's')})"]
        if not self.one_dof:
            lines.append(f"F(s) = ({_poly_text(self.f[0], 's')}) / ({_poly_text(self.f[1], 's')})")
        if self.dt is not None:
            lines.append(
                f"C(z) = ({_poly_text(self.c_z[0], 'z')}) / ({_poly_text(self.c_z[1], 'z')})"
                f"  (Tustin, dt = {self.dt:.6g} s)"
            )
            if not self.one_dof:
                lines.append(
                    f"F(z) = ({_poly_text(self.f_z[0], 'z')}) / ({_poly_text(self.f_z[1], 'z')})"
                )
        return "\n".join(lines)

    def as_dict(self) -> dict:
        out = {
            "C": [list(map(float, p)) for p in self.c],
            "F": [list(map(float, p)) for p in self.f],
        }
        if self.dt is not None:
            out["dt"] = self.dt
            out["C_z"] = [list(map(float, p)) for p in self.c_z]
            out["F_z"] = [list(map(float, p)) for p in self.f_z]
        return out
