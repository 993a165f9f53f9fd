"""How the crack grows: the local speed along the crack, the speed over a fixed window of
crack length, and the wake that paces it (docs/model/crack_growth.md), on the host.

Behind the tip the fibril has lost its polymers: the wake, of length c, carries the whole
interface force F and stretches by F·c/EA (EA the fibril's axial stiffness, E(φ) times
the section). Where that stretch is what the pulled end's motion goes into, the crack
advances at the wake-controlled speed

    v_wake = V0·EA/F        (d(F·c/EA)/dt = V0 at constant F)

and `wake_ratio` = v·F_init/(V0·EA) is about 1. Well below 1, the interface fails
nearly uniformly and the crack is not paced by the fibril's compliance.

All speeds are least squares of the blocks' arrival times against crack length (every
block weighs once, as in `metrics.two_segment_fit`), inverted: nm/s.
"""

from __future__ import annotations

import numpy as np

#: Crack-length window of `window_speed` (nm): past the first block, before the
#: accelerations seen at paper scale.
SPEED_WINDOW = (20.0, 200.0)
#: Half-width (nm) of the crack-length window of each point of `speed_profile`.
PROFILE_HALF_WIDTH = 50.0
#: A first segment whose speed over its last third exceeds this times that over its first
#: third is flagged as not linear (`stable_linear` False).
LINEAR_TOLERANCE = 1.5
#: Fewest arrivals a least-squares speed is taken over.
MIN_ARRIVALS = 3


def check_window(window, name: str = "speed_window") -> tuple[float, float]:
    """(low, high) nm of a crack-length window; ValueError naming the bounds otherwise."""
    try:
        lo, hi = (float(w) for w in window)
    except (TypeError, ValueError):
        raise ValueError(
            f"crack_metrics: {name} must be (low, high) in nm, got {window!r}"
        ) from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo >= 0):
        raise ValueError(
            f"crack_metrics: {name} bounds must be finite and >= 0, got ({lo}, {hi}) nm"
        )
    if hi <= lo:
        raise ValueError(
            f"crack_metrics: {name} bounds reversed or equal: low {lo} nm, high {hi} nm "
            "(give (low, high) with low < high)"
        )
    return lo, hi


def least_squares_speed(c, t) -> float:
    """1 / slope of arrival time t (s) against crack length c (nm): nm/s; inf where the
    arrivals take no time (blocks detaching together, to 1e-12 of the time), NaN with fewer than
    `MIN_ARRIVALS` arrivals."""
    c, t = np.asarray(c, float), np.asarray(t, float)
    if len(c) < MIN_ARRIVALS or np.ptp(c) == 0:
        return np.nan
    slope = np.polyfit(c, t, 1)[0]
    # arrivals within rounding of one another (times interpolated inside one step): together
    together = slope * np.ptp(c) <= 1e-12 * np.max(np.abs(t))
    return np.inf if together else float(1.0 / slope)


def speed_profile(c_b, t_b, half_width: float = PROFILE_HALF_WIDTH):
    """(crack lengths nm, local speeds nm/s): at each block's arrival, the least-squares
    speed of the arrivals within ±`half_width` of it (NaN with fewer than 3)."""
    c_b, t_b = np.asarray(c_b, float), np.asarray(t_b, float)
    near = np.abs(c_b[:, None] - c_b[None, :]) <= half_width * (1 + 1e-12)
    v = np.array([least_squares_speed(c_b[m], t_b[m]) for m in near])
    return c_b, v


def window_speed(c_b, t_b, window) -> tuple[float, str | None]:
    """(least-squares speed nm/s over the arrivals with c in `window`, NaN reason or None)."""
    lo, hi = window
    c_b, t_b = np.asarray(c_b, float), np.asarray(t_b, float)
    eps = 1e-9 * max(hi, 1.0)
    if not len(c_b):
        return np.nan, "no block detached in this run"
    if c_b[-1] < hi - eps:
        return np.nan, (
            f"the crack reached {c_b[-1]:.6g} nm, short of the window's end ({lo:g}, {hi:g}) nm"
        )
    inside = (c_b >= lo - eps) & (c_b <= hi + eps)
    if inside.sum() < MIN_ARRIVALS:
        return np.nan, (
            f"{int(inside.sum())} blocks arrived within the window ({lo:g}, {hi:g}) nm; "
            f"{MIN_ARRIVALS} are needed"
        )
    return least_squares_speed(c_b[inside], t_b[inside]), None


def segment_acceleration(c_b, t_b, crit_len: float) -> float:
    """Speed over the last third of the arrivals up to `crit_len` (the breakpoint fit's
    first segment) over that over its first third: about 1 for a linear regime; NaN with
    fewer than 2·`MIN_ARRIVALS` arrivals."""
    c_b, t_b = np.asarray(c_b, float), np.asarray(t_b, float)
    first = c_b <= crit_len + 1e-9 if np.isfinite(crit_len) else np.zeros(len(c_b), bool)
    n = int(first.sum())
    if n < 2 * MIN_ARRIVALS:
        return np.nan
    k = max(n // 3, MIN_ARRIVALS)
    c, t = c_b[first], t_b[first]
    return least_squares_speed(c[-k:], t[-k:]) / least_squares_speed(c[:k], t[:k])


def wake(c_b, t_b, time, force, initiation: float, ea: float, v0: float):
    """(F_init pN, the wake-controlled speed V0·EA/F_init nm/s, crack length nm maximising
    the wake stretch F(c)·c/EA, that stretch's maximum nm). F is the interface force (pN)
    at the output rows `time`, read at initiation and at each arrival by linear
    interpolation; `ea` pN, `v0` nm/s (NaN: unknown)."""
    c_b, t_b = np.asarray(c_b, float), np.asarray(t_b, float)
    time, force = np.asarray(time, float), np.asarray(force, float)
    if not len(c_b) or not len(time):
        return np.nan, np.nan, np.nan, np.nan
    f_init = float(np.interp(initiation, time, force))
    stretch = np.interp(t_b, time, force) * c_b  # pN·nm: EA times the wake's stretch
    i = int(np.argmax(stretch))
    with np.errstate(divide="ignore"):  # no force at initiation: an unbounded speed
        wake_speed = float(np.float64(v0 * ea) / f_init)
    return f_init, wake_speed, float(c_b[i]), float(stretch[i] / ea)
