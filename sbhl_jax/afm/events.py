"""Rupture events of fitted curves under the model: force at rupture, PIT, hazard on a grid.

Each observed rupture is judged along its curve's own loading history: under the
fitted model the probability integral transform u_k = 1 - exp(-H_k(x_k)) is
Uniform(0, 1) (H_k: the cumulative Bell hazard since the previous rupture, or,
for the end bond, over the last segment). The cumulative hazard on a force grid
lets model ruptures be drawn the same way (θ ~ Exp(1) solved for F*). Used by the
report (in-sample statistics) and the cross-validation (held-out ruptures).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .losses import bond_hazards, segment_forces

#: Force grid (pN above the segment's start force) on which rupture forces are drawn.
_DRAW_SPAN = 800.0


_DRAW_POINTS = 161


def _event_hazards(params, values, la, xr, mask, speed, k_c):
    """Per event: the force at its start and at rupture, and the cumulative-hazard curve on a grid.

    values: this curve's own values of the globals fitted per curve ({name: scalar}: b_c
    in a hierarchical fit, α0_c, ...).
    """
    for name, v in values.items():
        params = eqx.tree_at(lambda p, n=name: getattr(p, n), params, v)
    f_a, f_b = segment_forces(xr, la, params)
    n = jnp.sum(mask)
    k = jnp.arange(xr.shape[0])
    n_b = jnp.where(mask, n - 1 - k, 0).astype(float)
    is_end = k == n - 1
    grid = f_a[:, None] + jnp.linspace(0.0, _DRAW_SPAN, _DRAW_POINTS)[None, :]

    def cum(f_lo, f_hi, la_k, nb_k, end_k):
        h_s, h_e = bond_hazards(f_lo, f_hi, la_k, params, speed, k_c)
        return jnp.where(end_k, h_e, nb_k * h_s)

    h_obs = cum(f_a, f_b, la, n_b, is_end)
    h_grid = jax.vmap(
        lambda g, la_k, nb_k, e: cum(jnp.full_like(g, g[0]), g, jnp.full_like(g, la_k), nb_k, e)
    )(grid, la, n_b, is_end)
    return f_b, h_obs, grid, h_grid


#: Compiled once per shape (not per call: a second fit of the same curves reuses it).
_event_hazards_batch = jax.jit(jax.vmap(_event_hazards, in_axes=(None, 0, 0, 0, 0, 0, 0)))


#: The PIT integrated over a log-normal rate prefactor: the trapezoidal rule on ξ in
#: [-9, 9] (the normal density below 1e-17 outside), spectrally accurate for this smooth,
#: rapidly decaying integrand (within 2e-14 of adaptive quadrature for H in 1e-6 to 1e3,
#: s up to 4; Gauss-Hermite's 64 nodes were off by 3e-8 where the mass sits in a tail).
_MIXTURE_XI = np.linspace(-9.0, 9.0, 361)


_MIXTURE_W = np.exp(-0.5 * _MIXTURE_XI**2)
_MIXTURE_W /= _MIXTURE_W.sum()  # the weights of E[1] = 1 exactly: s = 0 gives 1 - exp(-H)


def mixture_pit(h, spread):
    """u = 1 - E[exp(-H e^(s ξ))], ξ ~ N(0, 1): the PIT of a rupture of cumulative hazard H
    (at the median prefactor) when the prefactor is log-normal with spread s (hazards are
    proportional to it, under Bell's law and DHS's alike)."""
    h = np.asarray(h, dtype=float)
    return 1.0 - np.sum(_MIXTURE_W * np.exp(-h[..., None] * np.exp(spread * _MIXTURE_XI)), axis=-1)


def median_hazard(spread) -> float:
    """H* with `mixture_pit`(H*, s) = 1/2: the cumulative hazard (at the median prefactor)
    where the predicted rupture CDF reaches one half (ln 2 at s = 0; bisection in log H,
    the PIT increasing in H)."""
    lo, hi = np.log(np.log(2.0)) - 12.0 * spread - 1.0, np.log(np.log(2.0)) + 12.0 * spread + 1.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mixture_pit(np.exp(mid), spread) < 0.5 else (lo, mid)
    return float(np.exp(0.5 * (lo + hi)))


def _medians(grid, h_grid, h_star):
    """Per event, the force (pN) where its cumulative hazard on the grid reaches h_star [C, K]
    (the predicted median rupture force; NaN where the grid ends below it)."""
    flat_g, flat_h = grid.reshape(-1, grid.shape[-1]), h_grid.reshape(-1, h_grid.shape[-1])
    med = np.array(
        [
            np.interp(hs, h, g) if h[-1] >= hs else np.nan
            for g, h, hs in zip(flat_g, flat_h, np.ravel(h_star), strict=True)
        ]
    )
    return med.reshape(grid.shape[:-1])


def event_statistics(params, values, la, batch, *, mixture=None):
    """Per curve and peak [C, K] (numpy): the chain force at rupture, its PIT value
    u = 1 - exp(-H), the median of its predicted rupture force (pN), whether it is the
    end bond, the mask of valid peaks, and the cumulative hazard on a force grid (for
    drawing model ruptures).

    params: the global parameters; values: {name: [C]}, each curve's own value of a global
    (b_c, α0_c, ...), the others `params`'; la [C, K]: the L_k (padding: any finite
    value); mixture: {"alpha0" or "alpha_end": s}, a prefactor not known per curve but
    log-normal with spread s: the PIT and the predicted median of its bond's ruptures
    integrate over it (`mixture_pit`, `median_hazard`). "h_grid" is at the median
    prefactor (`params`), without the mixture.
    """
    mask = np.asarray(batch.peak_mask)
    la = np.where(mask, np.asarray(la), 2.0 + 2.0 * np.asarray(batch.rupture_extension))
    f_b, h_obs, grid, h_grid = _event_hazards_batch(
        params,
        {n: jnp.asarray(v, dtype=float) for n, v in values.items()},
        jnp.asarray(la),
        batch.rupture_extension,
        batch.peak_mask,
        batch.speed,
        batch.spring_constant,
    )
    n = mask.sum(axis=1)
    is_end = np.arange(mask.shape[1])[None, :] == (n[:, None] - 1)
    h_obs = np.asarray(h_obs)
    pit = 1.0 - np.exp(-h_obs)
    h_grid = np.asarray(h_grid)
    h_star = np.full(mask.shape, np.log(2.0))  # where the predicted CDF reaches 1/2
    for name, s in (mixture or {}).items():
        bond = is_end if name == "alpha_end" else ~is_end
        pit = np.where(bond & mask, mixture_pit(np.where(mask, h_obs, 0.0), s), pit)
        h_star = np.where(bond, median_hazard(s), h_star)
    return {
        "mask": mask,
        "force": np.asarray(f_b),
        "pit": pit,
        "predicted_median": _medians(np.asarray(grid), h_grid, h_star),
        "is_end": is_end,
        "grid": np.asarray(grid),
        "h_grid": h_grid,
    }
