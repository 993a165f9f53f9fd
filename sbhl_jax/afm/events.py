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


def _event_hazards(params, b, la, xr, mask, speed, k_c):
    """Per event: the force at its start and at rupture, and the cumulative-hazard curve on a grid.

    b: this curve's persistence length (nm; its own b_c in a hierarchical fit).
    """
    params = eqx.tree_at(lambda p: p.persistence_length, params, b)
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


def event_statistics(params, b_c, la, batch):
    """Per curve and peak [C, K] (numpy): the chain force at rupture, its PIT value
    u = 1 - exp(-H), whether it is the end bond, the mask of valid peaks, and the
    cumulative hazard on a force grid (for drawing model ruptures).

    params: the global parameters; b_c [C]: each curve's persistence length;
    la [C, K]: the L_k (padding: any finite value).
    """
    mask = np.asarray(batch.peak_mask)
    la = np.where(mask, np.asarray(la), 2.0 + 2.0 * np.asarray(batch.rupture_extension))
    f_b, h_obs, grid, h_grid = _event_hazards_batch(
        params,
        jnp.asarray(b_c, dtype=float),
        jnp.asarray(la),
        batch.rupture_extension,
        batch.peak_mask,
        batch.speed,
        batch.spring_constant,
    )
    n = mask.sum(axis=1)
    return {
        "mask": mask,
        "force": np.asarray(f_b),
        "pit": 1.0 - np.exp(-np.asarray(h_obs)),
        "is_end": np.arange(mask.shape[1])[None, :] == (n[:, None] - 1),
        "grid": np.asarray(grid),
        "h_grid": np.asarray(h_grid),
    }
