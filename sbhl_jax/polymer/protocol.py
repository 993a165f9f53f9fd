"""Displacement protocols for pulling experiments: piecewise-linear x(t) (nm vs s)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import check_positive, is_concrete, show


class Protocol(eqx.Module):
    """Extension imposed at the pulling point, linear between breakpoints.

    `times` must increase strictly; the run ends at `times[-1]`. Calling it at
    a time t (s) gives the interpolated extension (nm).

    Args:
        times: [K] s, breakpoint times, K >= 2, strictly increasing.
        extensions: [K] nm, the extension at each breakpoint.

    Attributes:
        times: [K] s, breakpoint times.
        extensions: [K] nm, extension at each breakpoint.

    Raises:
        ValueError: the arrays are not 1-D of equal length >= 2, or (for concrete
            values) not finite, or `times` does not increase strictly.
    """

    times: jax.Array  # [K] s
    extensions: jax.Array  # [K] nm

    def __init__(self, times, extensions):
        t = jnp.asarray(times, dtype=float)
        x = jnp.asarray(extensions, dtype=float)
        if t.ndim != 1 or t.shape != x.shape or t.shape[0] < 2:
            raise ValueError(
                "Protocol: times and extensions must be 1-D of equal length >= 2, "
                f"got {t.shape} and {x.shape}"
            )
        if is_concrete(t) and is_concrete(x):
            tn, xn = np.asarray(t), np.asarray(x)
            if not (np.all(np.isfinite(tn)) and np.all(np.isfinite(xn))):
                raise ValueError("Protocol: times and extensions must be finite")
            if np.any(np.diff(tn) <= 0):
                i = int(np.argmax(np.diff(tn) <= 0))
                raise ValueError(
                    f"Protocol.times must increase strictly; times[{i + 1}] = {show(tn[i + 1])} "
                    f"follows {show(tn[i])}"
                )
        self.times = t
        self.extensions = x

    def __call__(self, t):
        return jnp.interp(t, self.times, self.extensions)

    def next_breakpoint(self, t):
        """Smallest breakpoint time strictly after t (the end time if none)."""
        later = jnp.where(self.times > t, self.times, self.times[-1])
        return jnp.min(later)

    @property
    def end_time(self):
        return self.times[-1]


def constant_speed(speed, x_max) -> Protocol:
    """x(t) = speed·t until x_max (speed in nm/s, x_max in nm).

    Args:
        speed: Pulling speed (nm/s), > 0.
        x_max: Final extension (nm), > 0, reached at t = x_max / speed.

    Returns:
        A two-breakpoint `Protocol` from (0, 0) to (x_max / speed, x_max).

    Raises:
        ValueError: `speed` or `x_max` is not finite and positive.
    """
    check_positive("pull", "speed", speed)
    check_positive("pull", "x_max", x_max)
    speed = jnp.asarray(speed, dtype=float)
    x_max = jnp.asarray(x_max, dtype=float)
    return Protocol(jnp.stack([0.0 * speed, x_max / speed]), jnp.stack([0.0 * x_max, x_max]))


def load_unload(speed, waypoints, x0=0.0) -> Protocol:
    """Visit the extensions `waypoints` (nm) in turn at constant |speed| (nm/s).

    Example: `load_unload(1e3, [150, 100, 250])` loads to 150 nm, unloads to
    100 nm, then reloads to 250 nm (paper Fig. 5).

    Args:
        speed: Speed (nm/s), > 0, of every leg.
        waypoints: Extensions (nm) to visit in turn.
        x0: Extension (nm) at t = 0.

    Returns:
        A `Protocol` with breakpoints at `x0` and each waypoint.

    Raises:
        ValueError: `speed` is not finite and positive, or two consecutive
            points are equal.
    """
    check_positive("load_unload", "speed", speed)
    pts = np.concatenate([[x0], np.asarray(waypoints, dtype=float)])
    if np.any(np.diff(pts) == 0):
        raise ValueError("load_unload: consecutive waypoints must differ")
    times = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(pts)) / float(speed))])
    return Protocol(times, pts)
