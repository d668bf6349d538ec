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
