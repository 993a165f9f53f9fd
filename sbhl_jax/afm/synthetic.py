"""Synthetic AFM sawtooth curves drawn with the package's own kinetics (`sb.pull`).

Each curve is one polymer of `sb.sample_population`, pulled with stochastic
thresholds; all polymers of one speed are pulled in one batch (they are
independent: a bundle pull shares only the extension). The force is rebuilt
exactly from the event log (Eq. 1 with the La of each segment) on a regular
grid, and Gaussian noise is added.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..params import PolymerParams, PopulationParams
from ..polymer.population import sample_population
from ..polymer.pull import pull
from ..polymer.wlc import wlc_force
from .curves import AFMCurve
from .losses import bond_hazards, predicted_ruptures

#: one program for a whole batch of curves (eager calls compile each operation per shape)
_wlc_force = jax.jit(wlc_force)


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
    # every curve's points on one grid, their forces in one call (one compiled program,
    # not one per curve length); curve i keeps the first len(x_i) points
    grid = np.arange(spacing, np.nanmax(ev[:, -1]) + tail, spacing)
    peaks = []
    la = np.empty((n_curves, grid.size))
    for i in range(n_curves):
        loops = ev[i, :-1]
        released = loops[np.isfinite(loops) & (loops < ev[i, -1])]
        peaks.append(np.concatenate([np.sort(released), [ev[i, -1]]]))
        la[i] = table[i, np.minimum(np.searchsorted(peaks[i], grid, side="left"), n_bonds)]
    force = np.asarray(_wlc_force(np.broadcast_to(grid, la.shape), la, params))
    curves, early = [], 0
    for i, p in enumerate(peaks):
        early += p.size - 1 < n_bonds
        x = np.arange(spacing, p[-1] + tail, spacing)
        seg = np.searchsorted(p, x, side="left")
        f = np.where(seg < p.size, force[i, : x.size], 0.0)
        f = f + noise * rng.standard_normal(x.shape)
        v = speeds[i % len(speeds)]
        curves.append(
            AFMCurve(extension=x, force=f, name=f"synthetic-{i:03d}", source="synthetic", speed=v)
        )
    return curves, peaks, {"early_detachment": int(early), "available_lengths": table}


def _sample_ruptures(params, b, la, theta_s, theta_e, speed):
    """Rupture forces and extensions of one curve by the threshold condition (exact first
    passage: θ ~ Exp(1)), and the end bond's cumulative hazard before its own segment."""
    params = eqx.tree_at(lambda p: p.persistence_length, params, b)
    f_star, x_star = predicted_ruptures(params, la, theta_s, theta_e, speed)
    x_start = jnp.concatenate([jnp.zeros((1,)), x_star[:-1]])
    f_a = wlc_force(x_start, la, params)
    _, h_e = bond_hazards(f_a, f_star, la, params, speed, jnp.inf)
    return f_star, x_star, jnp.sum(h_e[:-1])


_sample_batch = jax.jit(jax.vmap(_sample_ruptures, in_axes=(None, 0, 0, 0, 0, 0)))


def synthetic_sawtooth(
    key,
    n_curves: int,
    params: PolymerParams,
    *,
    n_bonds: int = 4,
    speeds=(1e2, 1e3, 1e4),
    noise: float = 10.0,
    noise_correlation: float = 0.0,
    persistence_spread: float = 0.0,
    alpha0_spread: float = 0.0,
    spacing: float = 0.5,
    tail: float = 30.0,
    extent: float | None = None,
    population: PopulationParams | None = None,
):
    """Sawtooth curves drawn from exactly the fit's model, with optional model error.

    Ruptures by the threshold condition with θ ~ Exp(1) (the exact first passage of the
    Bell process along each segment; `losses.predicted_ruptures`), every loop before the
    end bond: a draw whose end bond would have broken first is redrawn (the fit assumes
    all loops first), so this is the fit's likelihood up to that conditioning. Curves
    cycle through `speeds` (nm/s). Model error and correlated noise, for testing
    uncertainties: persistence_spread: each curve's b_c = b exp(s ξ_c), ξ_c ~ N(0, 1)
    (log-normal; the curves are fitted with one b); alpha0_spread: each curve's
    α0_c = α0 exp(s ξ_c) likewise (barrier heterogeneity across molecules; a hazard is
    proportional to α0, so the loops' thresholds are drawn as θ α0/α0_c, exactly);
    noise_correlation ρ: the noise is
    AR(1), e_j = ρ e_{j-1} + sqrt(1 - ρ²) σ ξ_j (marginal σ = `noise`).

    extent (nm): every curve sampled on the same grid up to there (one compiled fit
    shape for replicate data sets; it must exceed the longest contour length + tail);
    default: each curve up to its detachment + `tail`.

    Returns (curves, peaks, info): info["persistence_lengths"] the b_c, info["alpha0"]
    the α0_c, info["redrawn"] how many draws were redrawn.
    """
    if params.formation:
        raise ValueError("synthetic_sawtooth: params.formation must be False (see MODEL.md)")
    if not 0.0 <= noise_correlation < 1.0:
        raise ValueError(
            f"synthetic_sawtooth: noise_correlation must be in [0, 1), got {noise_correlation!r}"
        )
    from scipy.signal import lfilter  # optional heavy dependency: imported where it is needed

    speeds = list(speeds)
    k_pop, k_b, k_th, k_noise = jax.random.split(key, 4)
    pop = sample_population(k_pop, n_curves, n_bonds, population)
    table = np.asarray(pop.available_length_table())
    b_c = float(params.persistence_length) * np.exp(
        persistence_spread * np.asarray(jax.random.normal(k_b, (n_curves,)))
    )
    # a key of its own (folded from b's), so that the other draws do not change with it
    r_c = np.exp(
        alpha0_spread * np.asarray(jax.random.normal(jax.random.fold_in(k_b, 1), (n_curves,)))
    )
    v = np.array([speeds[i % len(speeds)] for i in range(n_curves)], dtype=float)
    x_star = np.zeros((n_curves, n_bonds + 1))
    todo = np.ones(n_curves, bool)
    redrawn, attempt = 0, 0
    while todo.any():
        if attempt > 100:
            raise RuntimeError("synthetic_sawtooth: end bond first in 100 draws; check params")
        th = np.asarray(
            jax.random.exponential(jax.random.fold_in(k_th, attempt), (n_curves, n_bonds + 1))
        )
        _, xs, h_before = _sample_batch(
            params, jnp.asarray(b_c), jnp.asarray(table), jnp.asarray(th[:, :-1] / r_c[:, None]),
            jnp.asarray(th[:, -1]), jnp.asarray(v),
        )  # fmt: skip
        ok = np.asarray(h_before) < th[:, -1]
        take = todo & ok
        x_star[take] = np.asarray(xs)[take]
        redrawn += int(np.sum(todo & ~ok))
        todo &= ~ok
        attempt += 1
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_noise)).ravel()[-1])
    curves, peaks = [], []
    rho = float(noise_correlation)
    for i in range(n_curves):
        p = x_star[i]
        if extent is not None and p[-1] + tail > extent:
            raise ValueError(
                f"synthetic_sawtooth: curve {i} detaches at {p[-1]:.4g} nm; extent {extent!r} "
                f"must exceed that + tail ({tail!r})"
            )
        x = np.arange(spacing, (p[-1] + tail) if extent is None else extent, spacing)
        seg = np.searchsorted(p, x, side="left")
        pc = eqx.tree_at(lambda q: q.persistence_length, params, float(b_c[i]))
        f = np.where(
            seg < p.size, np.asarray(wlc_force(x, table[i, np.minimum(seg, n_bonds)], pc)), 0.0
        )
        xi = rng.standard_normal(x.shape)
        xi[1:] *= np.sqrt(1.0 - rho**2)  # stationary from the first sample on
        e = lfilter([1.0], [1.0, -rho], xi)
        curves.append(
            AFMCurve(
                extension=x, force=f + noise * e, name=f"synthetic-{i:03d}", source="synthetic",
                speed=float(v[i]),
            )
        )  # fmt: skip
        peaks.append(p.copy())
    return (
        curves,
        peaks,
        {
            "persistence_lengths": b_c,
            "alpha0": float(params.alpha0) * r_c,
            "redrawn": redrawn,
            "available_lengths": table,
        },
    )
