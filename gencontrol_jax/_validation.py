"""Parameter validation helpers shared by plants, scenarios and controllers.

Checks run at construction time on concrete values and raise a ``ValueError``
that names the class, the field, its unit and the offending value. They are
skipped for traced values (inside ``jit``/``vmap``), where the data were already
checked when the object was first built.
"""

from typing import Any

import jax
import numpy as np


def concrete(value: Any) -> np.ndarray | None:
    """Return ``value`` as a numpy array, or ``None`` if it is traced."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return None


def _fmt(arr: np.ndarray) -> str:
    return f"{arr.item():g}" if arr.size == 1 else np.array2string(arr, precision=4)


def check_finite(owner: str, name: str, value: Any, unit: str = "") -> None:
    arr = concrete(value)
    if arr is not None and not np.all(np.isfinite(arr)):
        raise ValueError(f"{owner}: {name} must be finite, got {_fmt(arr)} {unit}".rstrip())


def check_positive(owner: str, name: str, value: Any, unit: str = "") -> None:
    """Raise unless every element of ``value`` is finite and > 0."""
    check_finite(owner, name, value, unit)
    arr = concrete(value)
    if arr is not None and not np.all(arr > 0):
        raise ValueError(f"{owner}: {name} must be > 0 {unit}, got {_fmt(arr)}".replace("  ", " "))


def check_nonnegative(owner: str, name: str, value: Any, unit: str = "") -> None:
    """Raise unless every element of ``value`` is finite and >= 0."""
    check_finite(owner, name, value, unit)
    arr = concrete(value)
    if arr is not None and not np.all(arr >= 0):
        raise ValueError(f"{owner}: {name} must be >= 0 {unit}, got {_fmt(arr)}".replace("  ", " "))


CONVERTER_FIELDS = (
    ("inductance", "H", check_positive),
    ("capacitance", "F", check_positive),
    ("switching_frequency", "Hz", check_positive),
    ("inductor_resistance", "ohm", check_nonnegative),
    ("capacitor_esr", "ohm", check_nonnegative),
    ("switch_resistance", "ohm", check_nonnegative),
    ("diode_drop", "V", check_nonnegative),
)


def check_converter(plant, *, duty_max_below_one: bool = False) -> None:
    """The shared checks of a DC-DC converter's parameters (those it has) and duty limits.

    ``duty_max_below_one``: the conversion ratio diverges at ``d = 1`` (buck-boost).
    """
    name = type(plant).__name__
    for field, unit, check in CONVERTER_FIELDS:
        if hasattr(plant, field):
            check(name, field, getattr(plant, field), unit)
    lo, hi = plant.duty_min, plant.duty_max
    top_ok = hi < 1.0 if duty_max_below_one else hi <= 1.0
    if not (0.0 <= lo < hi and top_ok):
        bound = "< 1" if duty_max_below_one else "<= 1"
        raise ValueError(
            f"{name}: duty limits must satisfy 0 <= duty_min < duty_max {bound}, "
            f"got duty_min={lo}, duty_max={hi}"
        )
