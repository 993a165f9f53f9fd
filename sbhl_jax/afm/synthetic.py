"""Synthetic AFM sawtooth curves drawn with the package's own kinetics (`sb.pull`).

Each curve is one polymer of `sb.sample_population`, pulled with stochastic
thresholds; all polymers of one speed are pulled in one batch (they are
independent: a bundle pull shares only the extension). The force is rebuilt
exactly from the event log (Eq. 1 with the La of each segment) on a regular
grid, and Gaussian noise is added.
"""

from __future__ import annotations

import jax
import numpy as np

from ..params import PolymerParams, PopulationParams
from ..population import sample_population
from ..pull import pull
from ..wlc import wlc_force
from .curves import AFMCurve


def synthetic_curves(
    key,
    n_curves: int,
    params: PolymerParams,
    *,
    n_bonds: int = 4,
    speeds=(1e2, 1e3, 1e4),
    noise: float = 10.0,
    spacing: float = 0.5,
    tail: float = 30.0,
    population: PopulationParams | None = None,
):
    """`n_curves` AFMCurves (extension nm, force pN) and their true rupture extensions.

    Curves cycle through `speeds` (nm/s). Returns (curves, peaks, info): peaks[i]
    the rupture extensions of curve i (loop releases, then the detachment);
    info["early_detachment"] counts curves whose end bond broke before every
    loop was released (their peaks then number fewer than n_bonds + 1).
    """
    if params.formation:
        raise ValueError("synthetic_curves: params.formation must be False (see MODEL.md)")
    speeds = list(speeds)
    k_pop, k_th, k_noise = jax.random.split(key, 3)
    pop = sample_population(k_pop, n_curves, n_bonds, population)
    table = np.asarray(pop.available_length_table())
    ev = np.full((n_curves, n_bonds + 1), np.nan)
    for j, v in enumerate(speeds):
        res = pull(pop, params, v, 2000.0, thresholds="stochastic", key=jax.random.fold_in(k_th, j))
        sel = np.arange(n_curves) % len(speeds) == j
        ev[sel] = np.asarray(res.events.extension)[sel]
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_noise)).ravel()[-1])
    curves, peaks, early = [], [], 0
    for i in range(n_curves):
        x_end = ev[i, -1]
        loops = ev[i, :-1]
        released = loops[np.isfinite(loops) & (loops < x_end)]
        early += released.size < n_bonds
        p = np.concatenate([np.sort(released), [x_end]])
        x = np.arange(spacing, x_end + tail, spacing)
        seg = np.searchsorted(p, x, side="left")
        la = table[i, np.minimum(seg, n_bonds)]
        f = np.where(seg < p.size, np.asarray(wlc_force(x, la, params)), 0.0)
        f = f + noise * rng.standard_normal(x.shape)
        v = speeds[i % len(speeds)]
        curves.append(
            AFMCurve(extension=x, force=f, name=f"synthetic-{i:03d}", source="synthetic", speed=v)
        )
        peaks.append(p)
    return curves, peaks, {"early_detachment": int(early), "available_lengths": table}
