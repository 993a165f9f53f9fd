"""Derived metrics of a chain run (SPEC 8), computed on the host with numpy.

The crack grows in jumps of one block length a. Its stable regime is "the
initial linear regime" of crack length against time, and the critical crack
size the crack length at its end. Two ways to find that end:

- "breakpoint" (the default): a continuous two-segment least-squares fit of the
  crack tip's arrival time at each block against crack length, over the whole
  history (initiation to the last detachment, or to an instability). The fitted
  breakpoint is the critical size, the first segment's slope the stable speed.
  Its one knob, the fewest blocks per segment (`min_points`, 3-10), moves
  neither by more than a few percent (MODEL.md, docs/parametric.md).
- "runaway" (the rule of earlier versions, kept for comparison): the regime ends
  at the first jump whose running speed over the last `window` jumps exceeds
  `kappa` times the least-squares speed of the jumps so far. Its answer swings
  with `window` (2x in the critical size at paper scale).
"""

from __future__ import annotations

import jax
import numpy as np

from . import wake as _wake

#: The scalar entries of `crack_metrics` that run directories and studies tabulate.
SCALAR_METRICS = (
    "initiation_time",
    "stable_speed",
    "critical_length",
    "critical_time",
    "peak_f_avg",
    "edge_displacement_at_peak",
    "edge_displacement_at_failure",
    "energy_dissipated",
    "energy_dissipated_critical",
    "initiation_toughness",
    "instability_time",
    "window_speed",
    "wake_ratio",
    "critical_length_wake",
    "stable_acceleration",
)


def _valid(result, name):
    k = int(np.asarray(result.n_outputs))
    return np.asarray(getattr(result, name))[:k]


def crack_jumps(time, crack):
    """Times at which the crack first reaches each new length, and those lengths."""
    time, crack = np.asarray(time), np.asarray(crack)
    grew = np.concatenate([[crack[0] > 0], np.diff(crack) > 0])
    return time[grew], crack[grew]


def exact_crack_jumps(block_detach_time, block_length):
    """Crack-tip arrival times from each block's detachment time (SPEC 5's crack tip).

    The tip reaches block j when blocks 0..j have all detached: at the running
    maximum of their detachment times. Returns (times, crack lengths) of the jumps.
    """
    td = np.asarray(block_detach_time, float)
    if td.size == 0 or not np.isfinite(td[0]):
        return np.array([]), np.array([])
    finite = np.isfinite(td)
    n_lead = int(np.argmin(finite)) if not finite.all() else td.size
    arrival = np.maximum.accumulate(td[:n_lead])
    lengths = block_length * (np.arange(n_lead) + 1.0)
    # blocks that join at the same instant make one jump to the farthest of them
    last = np.concatenate([arrival[1:] > arrival[:-1], [True]])
    return arrival[last], lengths[last]


def stable_regime(t_jump, c_jump, kappa=3.0, min_points=3, window=1):
    """(stable speed nm/s, index of the last jump in the regime, whether it ended by runaway).

    The running speed at jump j is taken over the last `window` jumps,
    (c_j - c_{j-w}) / (t_j - t_{j-w}): with w > 1 one fast jump (two blocks
    detaching almost together, which the random contour lengths make common)
    does not end the regime, a sustained acceleration does.
    """
    n = len(t_jump)
    if n < 2:
        return np.nan, n - 1, False
    end = n - 1
    speed = np.nan
    for j in range(1, n):
        m = j  # jumps 0..j-1 belong to the regime so far
        if m >= min_points:
            speed = np.polyfit(t_jump[:m], c_jump[:m], 1)[0]
            i = max(j - window, 0)
            dt = t_jump[j] - t_jump[i]
            running = (c_jump[j] - c_jump[i]) / dt if dt > 0 else np.inf
            if running > kappa * speed:
                return speed, j - 1, True
    m = n
    if m >= 2:
        speed = np.polyfit(t_jump[:m], c_jump[:m], 1)[0]
    return speed, end, False


METHODS = ("breakpoint", "runaway")

# Student's t, 97.5 % quantiles for 1-30 degrees of freedom (two-sided 95 % intervals)
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
         2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
         2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def t_quantile_975(df: float) -> float:
    """97.5 % quantile of Student's t with `df` degrees of freedom (a fractional Welch df is
    rounded down: the wider interval); past 30 the Cornish-Fisher series, within 1e-3."""
    if not df >= 1:
        return float("nan")
    if df < 31:
        return _T975[int(df) - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def mean_interval(values) -> tuple[float, float, int]:
    """(mean, half-width of its 95 % t-interval, n) over the finite entries of `values`."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return float("nan"), float("nan"), 0
    if len(v) == 1:
        return float(v[0]), float("nan"), 1
    hw = t_quantile_975(len(v) - 1) * float(np.std(v, ddof=1)) / np.sqrt(len(v))
    return float(np.mean(v)), float(hw), len(v)


def block_arrivals(block_detach_time, block_length):
    """(crack lengths a, 2a, ..., times the tip reached them): one point per block, so
    that blocks detaching together are as many points as blocks, not one."""
    td = np.asarray(block_detach_time, float)
    if td.size == 0 or not np.isfinite(td[0]):
        return np.array([]), np.array([])
    finite = np.isfinite(td)
    n_lead = int(np.argmin(finite)) if not finite.all() else td.size
    return block_length * (np.arange(n_lead) + 1.0), np.maximum.accumulate(td[:n_lead])


def two_segment_fit(c, t, min_points: int = 3, resolution: int = 8):
    """Continuous two-segment least squares of arrival time t against crack length c.

    t(c) = t_b + s1 (c - c_b) for c <= c_b, t_b + s2 (c - c_b) beyond, with the
    breakpoint c_b scanned in steps of 1/`resolution` of the point spacing and at
    least `min_points` points on each side. Fitting time against length weighs
    every block once, whatever its speed; the time of a jump is what is random.
    Returns (c_b nm, t_b s, 1/s1 stable speed nm/s, 1/s2 nm/s: inf for a segment
    with no duration), or NaNs with fewer than 2 `min_points` points.
    """
    c, t = np.asarray(c, float), np.asarray(t, float)
    n = len(c)
    if n < 2 * min_points or min_points < 2:
        return np.nan, np.nan, np.nan, np.nan
    lo, hi = c[min_points - 1], c[n - min_points]
    step = np.min(np.diff(c)) / resolution if n > 1 else 1.0
    cand = np.arange(lo, hi + 0.5 * step, step)
    # design [1, min(c - cb, 0), max(c - cb, 0)] for every candidate at once
    d = c[None, :] - cand[:, None]
    x = np.stack([np.ones_like(d), np.minimum(d, 0.0), np.maximum(d, 0.0)], axis=-1)
    xtx = np.einsum("kni,knj->kij", x, x)
    xty = np.einsum("kni,n->ki", x, t)
    # a candidate with all points on one side has a singular normal matrix: skip it
    ok = np.abs(np.linalg.det(xtx)) > 1e-12 * np.max(np.abs(xtx)) ** 3
    coef = np.full((len(cand), 3), np.nan)
    coef[ok] = np.linalg.solve(xtx[ok], xty[ok][..., None])[..., 0]
    sse = np.where(
        ok, np.sum((np.einsum("kni,ki->kn", x, np.nan_to_num(coef)) - t) ** 2, 1), np.inf
    )
    k = int(np.argmin(sse))
    t_b, s1, s2 = coef[k]
    inv = lambda s: 1.0 / s if s > 0 else np.inf  # noqa: E731
    return float(cand[k]), float(t_b), inv(s1), inv(s2)


def _speed(t, c):
    """Least-squares slope of crack length vs time (nm/s); NaN with fewer than 2 jumps."""
    return float(np.polyfit(t, c, 1)[0]) if len(t) >= 2 else np.nan


def _run_jumps(result, t, c):
    """The crack's jumps (times, lengths) and the blocks' arrivals: exact from the blocks'
    detachment times where the result has them, else read off the output rows."""
    if getattr(result, "block_detach_time", None) is not None:
        t_j, c_j = exact_crack_jumps(result.block_detach_time, result.block_length)
        c_b, t_b = block_arrivals(result.block_detach_time, result.block_length)
    else:
        t_j, c_j = crack_jumps(t, c)
        c_b, t_b = c_j, t_j
    return t_j, c_j, t_b, c_b


def _runaway_regime(t_j, c_j, kappa, min_points, window):
    """(speed, critical length, critical time, runaway speed, runaway, index of the last
    stable jump) by the "runaway" method."""
    crit_len = crit_time = runaway_speed = np.nan
    speed, last, runaway = stable_regime(t_j, c_j, kappa, min_points, window)
    if len(t_j):
        crit_len, crit_time = float(c_j[last]), float(t_j[last])
        runaway_speed = _speed(t_j[last:], c_j[last:])
    return speed, crit_len, crit_time, runaway_speed, runaway, last


def _breakpoint_regime(t_j, c_j, t_b, c_b, inst, kappa, min_points):
    """The same by the "breakpoint" method (a two-segment fit of the blocks' arrivals)."""
    # the history up to an instability: what follows it is another solver's
    before = t_b <= inst if np.isfinite(inst) else np.ones(len(t_b), bool)
    crit_len, crit_time, speed, runaway_speed = two_segment_fit(
        c_b[before], t_b[before], min_points
    )
    runaway = bool(runaway_speed > kappa * speed)
    if runaway:
        # a crack length the crack had: that of the last block before the breakpoint
        crit_len = float(c_b[before][c_b[before] <= crit_len + 1e-9][-1])
    elif before.any():
        # no acceleration: the regime lasts to the end of the history
        crit_len, crit_time = float(c_b[before][-1]), float(t_b[before][-1])
        speed = _speed(t_b[before], c_b[before])
        runaway_speed = np.nan
    last = max(int(np.searchsorted(c_j, crit_len + 1e-9)) - 1, 0)
    return speed, crit_len, crit_time, runaway_speed, runaway, last


def _onset(t_j, c_j, crit_len, crit_time, runaway, inst):
    """(critical length, critical time, dynamic onset): an instability before the
    critical time ends the stable regime there."""
    if not (len(t_j) and np.isfinite(crit_len)):
        return np.nan, np.nan, "instability" if np.isfinite(inst) else "none"
    onset = "runaway" if runaway else ("instability" if np.isfinite(inst) else "none")
    if np.isfinite(inst) and inst < crit_time:
        crit_time = inst
        before = t_j <= inst
        crit_len = float(c_j[before][-1]) if before.any() else 0.0
        onset = "instability"
    return crit_len, crit_time, onset


def _dynamic_speed(result, t_j, c_j, onset, last):
    """Least-squares speed of the jumps of a dynamic phase (nm/s); NaN without one."""
    switch = getattr(result, "switch_time", None)
    switch = np.nan if switch is None else float(np.asarray(switch))
    if not (np.isfinite(switch) and len(t_j)):
        return np.nan
    # from the crack before the switch's step: its last jump before the switch, and
    # at a runaway switch (whose own jump falls inside that step) the critical size
    first = max(int(np.searchsorted(t_j, switch)) - 1, 0)
    if onset == "runaway":
        first = min(first, last)
    return _speed(t_j[first:], c_j[first:]) if t_j[-1] >= switch else np.nan


def _growth(result, t, t_b, c_b, initiation, crit_len, config, speed_window, profile_half_width):
    """The entries of `crack_metrics` on how the crack grows (`wake` module)."""
    reasons = {}
    speed, why = _wake.window_speed(c_b, t_b, speed_window)
    if why:
        reasons["window_speed"] = why
    ea = v0 = np.nan
    if config is None:
        reasons["wake_speed"] = reasons["wake_ratio"] = reasons["wake_stretch_max"] = (
            "needs the run's V0 and EA: crack_metrics(result, config=...)"
        )
    else:
        ea = float(config.fibril.modulus) * float(config.fibril.area)
        v0 = float(config.loading.speed)
        if why:
            reasons["wake_ratio"] = f"no window speed: {why}"
    force = _valid(result, "interface_force")
    f_init, wake_speed, crit_wake, stretch = _wake.wake(c_b, t_b, t, force, initiation, ea, v0)
    if not len(c_b):
        for name in ("initiation_force", "wake_speed", "critical_length_wake"):
            reasons.setdefault(name, "no block detached in this run")
    accel = _wake.segment_acceleration(c_b, t_b, crit_len)
    if not np.isfinite(accel):
        reasons["stable_acceleration"] = (
            f"fewer than {2 * _wake.MIN_ARRIVALS} blocks arrived in the stable regime"
        )
    return {
        "speed_profile": _wake.speed_profile(c_b, t_b, profile_half_width),
        "window_speed": speed,
        "initiation_force": f_init,
        "wake_speed": wake_speed,
        "wake_ratio": float(np.float64(speed) / wake_speed),
        "critical_length_wake": crit_wake,
        "wake_stretch_max": stretch,
        "stable_acceleration": accel,
        "stable_linear": bool(accel <= _wake.LINEAR_TOLERANCE) if np.isfinite(accel) else None,
        "reasons": reasons,
    }


def crack_metrics(
    result,
    kappa: float = 3.0,
    min_points: int = 3,
    window: int = 1,
    method: str = "breakpoint",
    *,
    config=None,
    speed_window=_wake.SPEED_WINDOW,
    profile_half_width: float = _wake.PROFILE_HALF_WIDTH,
) -> dict:
    """Metrics of one run (or a list per run for a batched result), SPEC 8.

    `method` finds the end of the stable regime (module docstring): "breakpoint"
    (`min_points` blocks at least per segment; the regime ended by a runaway when
    the second segment is faster than `kappa` times the first) or "runaway"
    (`kappa`, `window`, and `min_points` jumps before a speed is fitted).

    Args:
        result: A `SimulationResult` of one run, or of a batch (leading axis).
        kappa: Runaway factor κ: a speed above `kappa` times the stable one ends the
            stable regime.
        min_points: "breakpoint": fewest blocks per segment; "runaway": jumps before
            a speed is fitted.
        window: "runaway": jumps in the running speed.
        method: "breakpoint" or "runaway".
        config: The run's `ChainConfig`: its V0 and EA give `wake_ratio` and
            `wake_stretch_max` (NaN with a reason without it).
        speed_window: (low, high) crack lengths, nm, of `window_speed`.
        profile_half_width: nm, half-width of each point's window in `speed_profile`.

    Returns:
        A dict (a list of dicts, one per run, for a batched result) with
        initiation_time (s), stable_speed (nm/s), critical_length (nm),
        critical_time (s), dynamic_onset ('runaway', 'instability' or 'none'),
        peak_f_avg (pN/nm), edge_displacement_at_peak (nm), edge_displacement_at_failure
        (nm), energy_dissipated (pN·nm, total), energy_dissipated_critical (pN·nm, up to
        the critical size), initiation_toughness (pN·nm dissipated at initiation),
        instability_time (s, NaN if none), runaway_speed (nm/s, the speed past the
        critical size: the second segment's, or with "runaway" the least-squares speed
        of the jumps from the critical size to the end), dynamic_speed (nm/s, the same
        over the jumps of a dynamic phase, from the crack length at the switch; NaN
        without one), the curves dissipated_vs_time and dissipated_vs_crack ((time or
        crack length, dissipated energy) pairs of arrays), and method. How the crack
        grows (`wake` module): speed_profile ((crack lengths nm, local speeds nm/s)),
        window_speed (nm/s over `speed_window`), initiation_force (pN, F_int at
        initiation), wake_speed (nm/s, V0·EA/F_init), wake_ratio (window_speed / wake_speed),
        critical_length_wake (nm, the crack length maximising F(c)·c/EA),
        wake_stretch_max (nm, that maximum), stable_acceleration (the first segment's
        speed over its last third over that over its first third), stable_linear
        (stable_acceleration <= `wake.LINEAR_TOLERANCE`; None where it is NaN), and
        reasons (metric -> why it is NaN, for these).

    Raises:
        ValueError: `method` is neither "breakpoint" nor "runaway"; `speed_window` is
            not (low, high) with 0 <= low < high; `profile_half_width` is not > 0.
    """
    if method not in METHODS:
        raise ValueError(f"crack_metrics: method must be one of {METHODS}, got {method!r}")
    speed_window = _wake.check_window(speed_window)
    if not float(profile_half_width) > 0 or not np.isfinite(profile_half_width):
        raise ValueError(
            f"crack_metrics: profile_half_width must be finite and > 0 nm, got {profile_half_width!r}"
        )
    growth = {
        "config": config,
        "speed_window": speed_window,
        "profile_half_width": profile_half_width,
    }
    n_out = np.asarray(result.n_outputs)
    if n_out.ndim:
        return [
            crack_metrics(
                jax.tree.map(lambda a, i=i: a[i], result),
                kappa,
                min_points,
                window,
                method,
                **growth,
            )  # fmt: skip
            for i in range(n_out.shape[0])
        ]
    t = _valid(result, "time")
    c = _valid(result, "crack_length")
    f_avg = _valid(result, "f_avg")
    u0 = _valid(result, "edge_displacement")
    n_att = _valid(result, "n_attached")
    k = int(n_out)
    diss = np.asarray(result.energy["dissipated"])[:k]
    inst = float(np.asarray(result.instability_time))
    t_j, c_j, t_b, c_b = _run_jumps(result, t, c)
    initiation = float(t_j[0]) if len(t_j) else np.nan
    if method == "runaway":
        speed, crit_len, crit_time, runaway_speed, runaway, last = _runaway_regime(
            t_j, c_j, kappa, min_points, window
        )
    else:
        speed, crit_len, crit_time, runaway_speed, runaway, last = _breakpoint_regime(
            t_j, c_j, t_b, c_b, inst, kappa, min_points
        )
    crit_len, crit_time, onset = _onset(t_j, c_j, crit_len, crit_time, runaway, inst)
    dynamic_speed = _dynamic_speed(result, t_j, c_j, onset, last)
    i_peak = int(np.argmax(f_avg))
    failed = np.nonzero(n_att == 0)[0]
    i_fail = int(failed[0]) if len(failed) else k - 1

    def at_time(curve, when):
        if not np.isfinite(when):
            return np.nan
        return float(curve[min(np.searchsorted(t, when), k - 1)])

    return {
        **_growth(result, t, t_b, c_b, initiation, crit_len, **growth),
        "initiation_time": initiation,
        "stable_speed": float(speed),
        "critical_length": crit_len,
        "critical_time": crit_time,
        "dynamic_onset": onset,
        "peak_f_avg": float(f_avg[i_peak]),
        "edge_displacement_at_peak": float(u0[i_peak]),
        "edge_displacement_at_failure": float(u0[i_fail]),
        "energy_dissipated": float(diss[-1]),
        "energy_dissipated_critical": at_time(diss, crit_time),
        "initiation_toughness": at_time(diss, initiation),
        "instability_time": inst,
        "runaway_speed": runaway_speed,
        "dynamic_speed": dynamic_speed,
        "dissipated_vs_time": (t, diss),
        "dissipated_vs_crack": (c, diss),
        "method": method,
    }
