"""Input checks shared by the parameter objects and the public entry points.

Checks run on concrete values only: inside `jit`, `vmap` or `grad` the values
are tracers and were already checked when the object was first built.
"""

from __future__ import annotations

import jax
import numpy as np


def is_concrete(value) -> bool:
    """True when `value` holds numbers we can look at (not a JAX tracer)."""
    return not isinstance(value, jax.core.Tracer)


def _as_numpy(value):
    return np.asarray(value, dtype=float)


def check_positive(owner: str, name: str, value) -> None:
    """Raise ValueError unless every entry of `value` is finite and > 0."""
    if not is_concrete(value):
        return
    arr = _as_numpy(value)
    bad = ~np.isfinite(arr) | (arr <= 0)
    if np.any(bad):
        shown = arr[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must be finite and > 0, got {shown!r}")


def check_nonnegative(owner: str, name: str, value) -> None:
    """Raise ValueError unless every entry of `value` is finite and >= 0."""
    if not is_concrete(value):
        return
    arr = _as_numpy(value)
    bad = ~np.isfinite(arr) | (arr < 0)
    if np.any(bad):
        shown = arr[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must be finite and >= 0, got {shown!r}")


def check_open_interval(owner: str, name: str, value, lo: float, hi: float) -> None:
    """Raise ValueError unless lo < value < hi (and finite)."""
    if not is_concrete(value):
        return
    arr = _as_numpy(value)
    bad = ~np.isfinite(arr) | (arr <= lo) | (arr >= hi)
    if np.any(bad):
        shown = arr[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must lie in ({lo}, {hi}), got {shown!r}")


def check_closed_interval(owner: str, name: str, value, lo: float, hi: float) -> None:
    """Raise ValueError unless lo <= value <= hi (and finite)."""
    if not is_concrete(value):
        return
    arr = _as_numpy(value)
    bad = ~np.isfinite(arr) | (arr < lo) | (arr > hi)
    if np.any(bad):
        shown = arr[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must lie in [{lo}, {hi}], got {shown!r}")


def check_count(owner: str, name: str, value) -> None:
    """Raise ValueError unless `value` is a non-negative integer."""
    if not is_concrete(value):
        return
    arr = _as_numpy(value)
    bad = ~np.isfinite(arr) | (arr < 0) | (arr != np.round(arr))
    if np.any(bad):
        shown = arr[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must be a non-negative integer, got {shown!r}")


def check_choice(owner: str, name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{owner}.{name} must be one of {sorted(choices)}, got {value!r}")


def require_x64() -> None:
    """Public entry points need float64: Bell rates overflow float32."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "sbhl_jax computes in float64 (the exponentials of the Bell rates "
            "overflow float32). Enable it before any JAX work: "
            "`jax.config.update('jax_enable_x64', True)` or JAX_ENABLE_X64=1."
        )
