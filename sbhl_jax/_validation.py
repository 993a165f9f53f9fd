"""Input checks shared by the parameter objects and the public entry points.

Checks run on concrete values only: inside `jit`, `vmap` or `grad` the values
are tracers and were already checked when the object was first built.
"""

from __future__ import annotations

import jax
import numpy as np

from ._cache import use_default_cache


def is_concrete(value) -> bool:
    """True when `value` holds numbers we can look at (not a JAX tracer)."""
    return not isinstance(value, jax.core.Tracer)


def show(value) -> str:
    """A value as a user typed it: `-1.0`, not `np.float64(-1.0)` (numpy 2's repr)."""
    if isinstance(value, bool | np.bool_):
        return repr(bool(value))
    if isinstance(value, int | np.integer):
        return repr(int(value))
    if isinstance(value, float | np.floating):
        return repr(float(value))
    if isinstance(value, np.ndarray | jax.Array) and np.ndim(value) == 0:
        return show(np.asarray(value).item())
    return repr(value)


def _as_numpy(owner: str, name: str, value):
    """`value` as given and as a float array; a string, bool, None or container of them is a TypeError
    here rather than a failure deep inside JAX (np.asarray('10', float) would pass)."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf":
        raise TypeError(f"{owner}.{name} must be a number, got {show(value)}")
    return arr, arr.astype(float)


def check_number(owner: str, name: str, value) -> None:
    """Raise TypeError unless `value` is numeric (a number or an array of numbers)."""
    if is_concrete(value):
        _as_numpy(owner, name, value)


def check_positive(owner: str, name: str, value) -> None:
    """Raise ValueError unless every entry of `value` is finite and > 0."""
    if not is_concrete(value):
        return
    raw, arr = _as_numpy(owner, name, value)
    bad = ~np.isfinite(arr) | (arr <= 0)
    if np.any(bad):
        shown = raw[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must be finite and > 0, got {show(shown)}")


def check_nonnegative(owner: str, name: str, value) -> None:
    """Raise ValueError unless every entry of `value` is finite and >= 0."""
    if not is_concrete(value):
        return
    raw, arr = _as_numpy(owner, name, value)
    bad = ~np.isfinite(arr) | (arr < 0)
    if np.any(bad):
        shown = raw[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must be finite and >= 0, got {show(shown)}")


def check_open_interval(owner: str, name: str, value, lo: float, hi: float) -> None:
    """Raise ValueError unless lo < value < hi (and finite)."""
    if not is_concrete(value):
        return
    raw, arr = _as_numpy(owner, name, value)
    bad = ~np.isfinite(arr) | (arr <= lo) | (arr >= hi)
    if np.any(bad):
        shown = raw[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must lie in ({lo}, {hi}), got {show(shown)}")


def check_closed_interval(owner: str, name: str, value, lo: float, hi: float) -> None:
    """Raise ValueError unless lo <= value <= hi (and finite)."""
    if not is_concrete(value):
        return
    raw, arr = _as_numpy(owner, name, value)
    bad = ~np.isfinite(arr) | (arr < lo) | (arr > hi)
    if np.any(bad):
        shown = raw[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must lie in [{lo}, {hi}], got {show(shown)}")


def check_count(owner: str, name: str, value) -> None:
    """Raise ValueError unless `value` is a non-negative integer."""
    if not is_concrete(value):
        return
    raw, arr = _as_numpy(owner, name, value)
    bad = ~np.isfinite(arr) | (arr < 0) | (arr != np.round(arr))
    if np.any(bad):
        shown = raw[bad].ravel()[0]
        raise ValueError(f"{owner}.{name} must be a non-negative integer, got {show(shown)}")


def check_int(owner: str, name: str, value, minimum: int) -> None:
    """Raise unless `value` is an integer (a Python or numpy int, not 3.5 or 3.0) >= minimum.

    For the static counts that size arrays: a float there fails inside JAX, far from its cause."""
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise TypeError(f"{owner}.{name} must be an integer, got {show(value)}")
    if value < minimum:
        raise ValueError(f"{owner}.{name} must be >= {minimum}, got {show(value)}")


def check_optional_int(owner: str, name: str, value, minimum: int) -> None:
    """`check_int`, with None allowed (a value derived later)."""
    if value is not None:
        check_int(owner, name, value, minimum)


def check_type(owner: str, name: str, value, cls) -> None:
    """Raise TypeError unless `value` is a `cls` (a nested parameter object)."""
    if not isinstance(value, cls):
        raise TypeError(
            f"{owner}.{name} must be a {cls.__name__}, got {type(value).__name__} {show(value)}"
        )


def check_choice(owner: str, name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{owner}.{name} must be one of {sorted(choices)}, got {value!r}")


def require_x64() -> None:
    """Public entry points need float64: Bell rates overflow float32. Every entry point
    passes here before it compiles: the place to apply the default compilation cache."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "sbhl_jax computes in float64 (the exponentials of the Bell rates "
            "overflow float32). Enable it before any JAX work: "
            "`jax.config.update('jax_enable_x64', True)` or JAX_ENABLE_X64=1."
        )
    use_default_cache()
