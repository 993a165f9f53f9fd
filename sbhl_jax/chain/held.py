"""The chain's polymers with their bonds held: what the Newmark solver's held segments use
(docs/model/dynamic.md, "Held segments"; `DynamicParams.held_rtol`).

Over the nanoseconds that follow a slip of a yielded spring (or a fibril's failure), the
chain rings at ω ≈ 2 sqrt(k/m) and Newmark steps of ~1e-12 s resolve it, while the Bell
rates (1e3-1e4/s) move no rate integral by more than ~1e-5 of its threshold: no bond can
break. So for as long as `kinetics.hold_time` guarantees that, the bonds are held and
each block's polymer force F_p,i(u_i) = Σ_k F(u_i; La_k), a function of the block's
displacement alone, is replaced by its interpolant at the Chebyshev nodes of a bracket
around it (`fit_blocks`): the steps then cost the chain's arithmetic, not a pass over
every polymer, and the rate integrals are caught up by one trapezoid over the whole
segment, a step that obeys every rule of the kinetics' step control (the bound covers it).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..polymer.kinetics import BondState, BondTables, hold_time
from ..polymer.wlc import wlc_force
from .layout import columns

#: the bracket leans this fraction of its half-width the way the block moves
LEAN = 0.75


#: the degree of each block's polynomial; its error falls as the bracket's width to the
#: power DEGREE + 1 (a cubic's bracket for the same error is ten times narrower)
DEGREE = 7
_NODES = np.cos(np.pi * (np.arange(DEGREE + 1) + 0.5) / (DEGREE + 1))  # Chebyshev, 1st kind
# Chebyshev coefficients from the values at the nodes (a discrete cosine transform), and
# the monomial coefficients in t from those
_TO_CHEB = (2.0 / (DEGREE + 1)) * np.cos(
    np.pi * np.outer(np.arange(DEGREE + 1), np.arange(DEGREE + 1) + 0.5) / (DEGREE + 1)
)
_TO_CHEB[0] *= 0.5


def _chebyshev_powers(n):
    """[n, n]: column k holds the monomial coefficients of T_k (T_k+1 = 2t T_k - T_k-1)."""
    out = np.zeros((n, n))
    out[0, 0] = 1.0
    if n > 1:
        out[1, 1] = 1.0
    for k in range(1, n - 1):
        out[1:, k + 1] = 2.0 * out[:-1, k]
        out[:, k + 1] -= out[:, k - 1]
    return out


_TO_POWERS = _chebyshev_powers(DEGREE + 1) @ _TO_CHEB


class BlockFit(eqx.Module):
    """Each block's polymer force as a polynomial of degree `DEGREE` on its bracket
    [lo, hi] (bonds held): F_p,i = Σ_k a_k t^k with t = (2 u_i - lo_i - hi_i)/(hi_i - lo_i),
    the interpolant at the Chebyshev nodes."""

    lo: jax.Array  # [n] nm
    hi: jax.Array  # [n] nm
    coef: jax.Array  # [DEGREE + 1, n] pN, a_0 first


def fit_force(fit: BlockFit, u):
    """(F_p,i [n] pN, dF_p,i/du_i [n] pN/nm) of the fit at displacements u [n]."""
    half = 0.5 * (fit.hi - fit.lo)
    t = (u - 0.5 * (fit.lo + fit.hi)) / half
    f, df = fit.coef[DEGREE], jnp.zeros_like(t)
    for a in fit.coef[DEGREE - 1 :: -1]:  # Horner, value and derivative
        df = df * t + f
        f = f * t + a
    return f, df / half


def fit_work(fit: BlockFit, u0, u1):
    """[n] pN·nm: the work ∫ F_p,i du from u0 to u1 [n] (both on the brackets) of the
    fit: the change of each block's polymers' stored energy, the bonds held."""
    half = 0.5 * (fit.hi - fit.lo)
    mid = 0.5 * (fit.lo + fit.hi)

    def antiderivative(t):  # Σ a_k t^(k+1)/(k+1), Horner
        a = fit.coef[DEGREE] / (DEGREE + 1)
        for k in range(DEGREE - 1, -1, -1):
            a = a * t + fit.coef[k] / (k + 1)
        return a * t

    return half * (antiderivative((u1 - mid) / half) - antiderivative((u0 - mid) / half))


def end_forces(fit: BlockFit, blocks, bonds: BondState, tables: BondTables, params):
    """[2, w, K] pN: the forces of the polymers of `blocks` [K] at their brackets' lower
    and upper ends, evaluated as `fit_blocks` evaluates them (the same points)."""
    lo, hi = fit.lo[blocks], fit.hi[blocks]
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    x = mid + half * jnp.asarray([-1.0, 1.0], lo.dtype)[:, None]  # [2, K], as in _fit_columns
    la = columns(bonds.available_length, tables)[:, blocks]
    att = columns(bonds.attached, tables)[:, blocks]
    return jnp.where(att, wlc_force(x[:, None, :], la[None], params), 0.0)


def off_bracket(fit: BlockFit, u):
    """[n] bool: the blocks whose displacement u [n] lies off their bracket."""
    return (u < fit.lo) | (u > fit.hi)


def _kinks(u, la, att, params):
    """(below, above) [n] nm: each block's nearest points below and above u where one of
    its polymers' force law is not analytic: the odd continuation at x = 0 and the tangent
    continuation at |x| = z_reg La (the force is C¹ there, not C²). A bracket between them
    holds an analytic function, whose Chebyshev coefficients decay geometrically."""
    reg = params.z_reg * la
    points = jnp.concatenate([reg, -reg, jnp.zeros_like(reg[:1])])  # [2w + 1, n]
    live = jnp.concatenate([att, att, jnp.any(att, axis=0, keepdims=True)])
    below = jnp.max(jnp.where(live & (points <= u), points, -jnp.inf), axis=0)
    above = jnp.min(jnp.where(live & (points > u), points, jnp.inf), axis=0)
    return below, above


def _fit_columns(u, velocity, halfwidth, la, att, params):
    """`fit_blocks` for the blocks whose polymers' available lengths and attachment are
    la, att [w, k] (u, velocity, halfwidth [k]): (fit, error estimate [k], the polymers'
    forces at the nodes and the ends [DEGREE + 3, w, k])."""
    lean = LEAN * jnp.sign(velocity)
    below, above = _kinks(u, la, att, params)
    lo = jnp.maximum(u - halfwidth * (1.0 - lean), below)
    hi = jnp.minimum(u + halfwidth * (1.0 + lean), above)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    t = jnp.asarray(np.concatenate([_NODES, [-1.0, 1.0]]), u.dtype)  # the nodes, then the ends
    x = mid[None, None, :] + half[None, None, :] * t[:, None, None]
    forces = jnp.where(att, wlc_force(x, la[None], params), 0.0)  # [N + 2, w, k]
    values = jnp.sum(forces, axis=1)
    nodes, ends = values[: DEGREE + 1], values[DEGREE + 1 :]
    cheb = jnp.abs(jnp.asarray(_TO_CHEB, u.dtype) @ nodes)
    fit = BlockFit(lo, hi, jnp.asarray(_TO_POWERS, u.dtype) @ nodes)
    ratio = jnp.minimum(cheb[-1] / jnp.maximum(cheb[-2], jnp.finfo(u.dtype).tiny), 0.9)
    estimate = (cheb[-1] + cheb[-2]) / (1.0 - ratio)
    # and checked where an interpolant at these nodes errs most, at the bracket's ends
    missed = jnp.max(jnp.abs(jnp.stack([fit_force(fit, lo)[0], fit_force(fit, hi)[0]]) - ends), 0)
    return fit, jnp.maximum(estimate, missed), forces


def fit_blocks(u, velocity, halfwidth, bonds: BondState, tables: BondTables, params):
    """(the `BlockFit` of every block on a bracket of width 2·`halfwidth` [n] (nm) around
    u [n], leaning `LEAN` of it the way the block moves (`velocity` [n]) and cut where a
    polymer's force law stops being analytic (`_kinks`); each fit's error estimate [n]
    (pN): its last two Chebyshev coefficients over one less the ratio of the last to the
    one before (the tail of a geometric decay), or its error at the bracket's ends where
    that is larger.

    `DEGREE` + 3 evaluations of every polymer's force: at the Chebyshev nodes, and at the
    ends, whose forces [2, M] (pN; slot j·n + b the j-th polymer of block b) come back
    third, for `block_hold`."""
    la, att = columns(bonds.available_length, tables), columns(bonds.attached, tables)
    fit, err, forces = _fit_columns(u, velocity, halfwidth, la, att, params)
    return fit, err, forces[DEGREE + 1 :].reshape(2, -1)


def update(fit: BlockFit, stale, before: BondState, after: BondState, slots, tables, params):
    """(`fit` for the bonds `after` instead of `before`, the blocks to be refitted [n]):
    the polymers of `slots` [E] (a step's event slots, the only ones whose available
    length or attachment can change; M or more: none) each add the interpolant of their
    force's change, at their block's Chebyshev nodes, to their block's fit (the fit is
    linear in the node values). A block whose bracket now holds a kink of a changed
    polymer (a formed bond shortens La) is flagged to be refitted."""
    w, n = tables.shape
    valid = slots < w * n
    idx = jnp.where(valid, slots, 0)
    block = idx % n  # slot j·n + b holds the j-th polymer of block b
    la0, la1 = before.available_length[idx], after.available_length[idx]
    att0, att1 = before.attached[idx], after.attached[idx]
    lo, hi = fit.lo[block], fit.hi[block]
    x = 0.5 * (lo + hi) + 0.5 * (hi - lo) * jnp.asarray(_NODES, lo.dtype)[:, None]  # [N, E]
    f0 = jnp.where(att0, wlc_force(x, la0, params), 0.0)
    f1 = jnp.where(att1, wlc_force(x, la1, params), 0.0)
    delta = jnp.where(valid, jnp.asarray(_TO_POWERS, lo.dtype) @ (f1 - f0), 0.0)
    coef = fit.coef.at[:, block].add(delta)  # a block with several changes adds them all
    # a kink of a changed polymer inside its block's bracket (x = 0 never moves)
    reg = params.z_reg * la1
    kink = valid & att1 & (((reg > lo) & (reg < hi)) | ((-reg > lo) & (-reg < hi)))
    return BlockFit(fit.lo, fit.hi, coef), stale | jnp.zeros((n,), bool).at[block].max(kink)


#: blocks fitted together in one pass of `refit` (a pass evaluates their polymers at the
#: DEGREE + 3 points: 4 blocks of the paper's 500 polymers cost a fifth of one evaluation
#: of a 200-block chain's polymers)
REFIT_BLOCKS = 4


def resize(err, tol, least, most):
    """The factor on a bracket's half-width h that brings a fit's error (∝ h^(DEGREE+1))
    to about half its tolerance, within [least, most] (arrays or scalars)."""
    ratio = tol / jnp.maximum(err, jnp.finfo(err.dtype).tiny)
    return jnp.clip(0.9 * ratio ** (1.0 / (DEGREE + 1)), least, most)


class Refit(eqx.Module):
    """What `refit` returns: the fit, each block's error estimate [n] (pN) and half-width
    for its next fit [n] (nm), the blocks still stale [n], the polymers' forces at the
    brackets' ends [2, w, n] (pN; None where not asked for) and the blocks fitted."""

    fit: BlockFit
    err: jax.Array
    halfwidth: jax.Array
    stale: jax.Array
    ends: jax.Array | None
    count: jax.Array


def refit(
    fit: BlockFit,
    stale,
    u,
    velocity,
    halfwidth,
    bonds,
    tables,
    params,
    tol,
    tries,
    passes,
    *,
    err=None,
    ends=None,
):
    """`fit` with the blocks flagged `stale` [n] fitted anew on brackets of half-width
    `halfwidth` [n] (`fit_blocks`' brackets), `REFIT_BLOCKS` at a time, in `passes` passes
    at most: the polymers of those blocks alone are evaluated. A block whose error
    estimate exceeds `tol` (pN) is fitted again on a bracket shrunk to meet it, `tries`
    fits at most; one within it gets the half-width that brings its next fit's error to
    about half the tolerance. `err` [n] and `ends` ([2, w, n], the polymers' forces at the
    brackets' ends): the other blocks' values, updated for those fitted (a `Refit`)."""
    la_all, att_all = columns(bonds.available_length, tables), columns(bonds.attached, tables)
    n = u.shape[0]

    def cond(c):
        return jnp.any(c[0].stale) & (c[1] < passes)

    def body(c):
        r, k, left = c
        (idx,) = jnp.nonzero(r.stale, size=REFIT_BLOCKS, fill_value=-1)
        idx = jnp.where(idx < 0, idx[0], idx)  # a pass of fewer blocks fits one twice
        h = r.halfwidth[idx]
        sub, e, forces = _fit_columns(
            u[idx], velocity[idx], h, la_all[:, idx], att_all[:, idx], params
        )
        # a miss is fitted again on a narrower bracket
        miss = (e > tol) & (left[idx] > 1)
        factor = resize(e, tol, jnp.where(miss, 0.1, 0.5), jnp.where(miss, 0.9, 2.0))
        # `set`, not `add`: a block picked twice gets the same values twice
        r = Refit(
            BlockFit(
                r.fit.lo.at[idx].set(sub.lo),
                r.fit.hi.at[idx].set(sub.hi),
                r.fit.coef.at[:, idx].set(sub.coef),
            ),
            r.err.at[idx].set(e),
            r.halfwidth.at[idx].set(h * factor),
            r.stale.at[idx].set(miss),
            None if r.ends is None else r.ends.at[:, :, idx].set(forces[DEGREE + 1 :]),
            r.count + jnp.minimum(jnp.sum(r.stale, dtype=jnp.int32), REFIT_BLOCKS),
        )
        return r, k + 1, left.at[idx].set(left[idx] - 1)

    start = Refit(
        fit,
        jnp.zeros_like(u) if err is None else err,
        halfwidth,
        stale,
        ends,
        jnp.asarray(0, jnp.int32),
    )
    left = jnp.full((n,), tries, jnp.int32)
    r, _, _ = jax.lax.while_loop(cond, body, (start, jnp.asarray(0, jnp.int32), left))
    # a block out of tries keeps its last fit, with its error; still stale: those the
    # passes did not reach, or a miss not yet retried
    return r


def block_hold(ends, bonds: BondState, tables: BondTables, params, tol, blocks=None, frozen=None):
    """How long (s) each block's bonds can be held while it stays on its bracket [n]:
    `kinetics.hold_time` of its polymers' forces at the bracket's ends (`ends` [2, M],
    pN, from `fit_blocks`; a polymer's force grows with the extension), the least over
    them. `blocks` [K]: those blocks' alone, `ends` [2, w, K] their polymers' forces.
    `frozen` ([n], or [K] with `blocks`): blocks that unload over the whole bracket (it
    lies below their largest displacement less `unload_hysteresis`): their rate
    integrals stand still, in the steps and in the segment's catch-up alike, so nothing
    bounds their hold (inf)."""
    w, n = tables.shape
    if blocks is None:
        slots = hold_time(bonds, tables, ends[0], ends[1], params, tol)
        hold = jnp.min(slots.reshape(w, n), axis=0)
    else:
        index = (jnp.arange(w)[:, None] * n + blocks[None, :]).reshape(-1)
        ends = ends.reshape(2, -1)
        slots = hold_time(bonds, tables, ends[0], ends[1], params, tol, index=index)
        hold = jnp.min(slots.reshape(w, -1), axis=0)
    return hold if frozen is None else jnp.where(frozen, jnp.inf, hold)
