"""The fitting problem of `fit_afm`: curves packed into a batch, the per-curve loss, bounds.

Global parameters θ_g = (b, α0, Δx_f, α_e, Δx_e) (`GLOBAL_NAMES`), and under the DHS
law the barriers (ΔG_f, ΔG_e) (`DHS_NAMES`), fitted in log space within bounds; per-curve nuisance parameters θ_l: the L_k (one per peak)
and, by model variant (`VARIANTS`, a `Layout`), a force baseline offset f_c
and/or a log persistence length log b_c drawn about the population mean, and
(`Layout.heterogeneity`) log rate prefactors log α0_c, log α_e,c drawn the same way. A
`Problem` holds everything a (re)fit of the same curves needs; the solvers are
in `sbhl_jax.afm.solve`.
"""

from __future__ import annotations

import dataclasses
import typing

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..params import PolymerParams
from ..polymer.wlc import wlc_extension
from .curves import AFMCurve
from .losses import (
    force_curve_loss,
    point_residuals,
    rupture_nll,
    segment_index,
    segment_roles,
    segment_terms,
)

#: The fitted global parameters, in the order of the log-space vector (Bell's law).
GLOBAL_NAMES = ("persistence_length", "alpha0", "dx_break", "alpha_end", "dx_end")

#: The globals the DHS law adds (`PolymerParams(kinetics="dhs")`): the barriers ΔG (kT) of
#: the sacrificial and end bonds; its shape ν is the fit's choice, held.
DHS_NAMES = ("barrier_break", "barrier_end")


def global_names(kinetics: str = "bell") -> tuple:
    """The fitted global parameters under a rate law, in the order of log θ_g."""
    return GLOBAL_NAMES + (DHS_NAMES if kinetics == "dhs" else ())


#: Default bounds (nm, 1/s): wide, physical ranges; a fit that ends on one says so.
DEFAULT_BOUNDS = {
    "persistence_length": (0.01, 10.0),
    "alpha0": (1e-10, 1e4),
    "dx_break": (0.01, 5.0),
    "alpha_end": (1e-10, 1e4),
    "dx_end": (0.01, 5.0),
    "barrier_break": (1.0, 200.0),
    "barrier_end": (1.0, 200.0),
}


#: Each L_k is held to x_k/L_k = z_k in [Z_RUPTURE_MIN, z_reg] at its own rupture x_k. Below
#: Z_RUPTURE_MIN the chain would break at < 1 pN (any b >= 0.05 nm), no detectable peak;
#: without the bound a segment whose data carry no WLC rise (an adhesion spike at the
#: contact, a flat stretch) sends L_k to infinity, where the loss is flat and 1/k_p ∝ L_k
#: overflows its Hessian (the JPK fit's NaN). Above z_reg the chain is on the tangent
#: continuation of Eq. (1), not on the physics.
Z_RUPTURE_MIN = 0.02


class CurveBatch(eqx.Module):
    """Curves padded to common shapes, ready to vmap: C curves, T points, K peaks."""

    extension: jax.Array  # [C, T] nm
    force: jax.Array  # [C, T] pN
    point_mask: jax.Array  # [C, T] bool: points in the force-curve loss
    rupture_extension: jax.Array  # [C, K] nm, increasing; the last valid one detaches
    peak_mask: jax.Array  # [C, K] bool, valid peaks first
    noise: jax.Array  # [C] pN, σ of the force noise
    speed: jax.Array  # [C] nm/s
    spring_constant: jax.Array  # [C] pN/nm (inf: no cantilever in series)


#: The rate prefactors that may vary from curve to curve (`Layout.heterogeneity`): a
#: rupture's hazard is proportional to them, so a held-out curve's PIT integrates over
#: their log-normal population exactly (`uncertainty.held_out_pit`).
HETEROGENEOUS = ("alpha0", "alpha_end")


class Layout(typing.NamedTuple):
    """Which per-curve parameters follow the L_k in θ_l:
    [log L_1..K, f_c?, log g_c for each global g of `per_curve`]; and what the end bond's
    likelihood is conditioned on."""

    offset: bool = False  # a force baseline offset f_c (pN) per curve
    hierarchical: bool = False  # log b_c per curve, prior N(log b, s²)
    # further globals drawn per curve (`HETEROGENEOUS`), log g_c ~ N(log g, s_g²): barrier
    # heterogeneity across molecules (Raible & Reimann, EPL 2006)
    heterogeneity: tuple = ()
    # the end bond's survival counted from the last loop on (`losses.rupture_nll`)
    end_after_loops: bool = True

    @property
    def per_curve(self) -> tuple:
        """The global parameters with a value per curve, in θ_l order (b first)."""
        return (("persistence_length",) if self.hierarchical else ()) + tuple(self.heterogeneity)

    @property
    def end_bond(self) -> str:
        """`fit_afm`'s end_bond of this layout: "after_loops" or "whole_curve"."""
        return "after_loops" if self.end_after_loops else "whole_curve"

    @property
    def n_extra(self) -> int:
        return int(self.offset) + len(self.per_curve)

    def column(self, name: str, n_peaks: int) -> int:
        """The θ_l column of the per-curve global `name`, after the `n_peaks` L_k."""
        return n_peaks + int(self.offset) + self.per_curve.index(name)


#: The layout of the shared variant: the default of the loss functions.
SHARED = Layout()


def spread_array(layout: Layout, spread) -> jax.Array:
    """The spreads s of `layout.per_curve` as a float array [max(1, n)] (a scalar: the same
    for each)."""
    n = max(1, len(layout.per_curve))
    return jnp.broadcast_to(jnp.asarray(spread, dtype=float).reshape(-1), (n,))


def fitted_spreads(layout: Layout, spreads: dict | None):
    """A fit's spreads ({name: s}) in `layout.per_curve` order, where its refits and its
    loss terms take them; 1.0 where it has none."""
    if not spreads:
        return 1.0
    return np.asarray([spreads[n] for n in layout.per_curve])


#: The model variants of `fit_afm(variant=...)`.
VARIANTS = {
    "shared": SHARED,
    "offset": Layout(offset=True),
    "hierarchical": Layout(hierarchical=True),
    "hierarchical+offset": Layout(offset=True, hierarchical=True),
}


#: |f_c| bound (pN) of the per-curve force offset: a baseline residual, not a force scale.
OFFSET_BOUND = 200.0


@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything a refit of the same curves needs (bootstrap, cross-validation)."""

    batch: CurveBatch
    layout: Layout
    model: PolymerParams  # kT, the rate law and its ν; the fitted fields are log θ_g's
    lo: jax.Array  # [n_g] log bounds of θ_g, in `names` order
    hi: jax.Array
    lo_l: jax.Array  # [C, K + n_extra] bounds of θ_l
    hi_l: jax.Array
    free_l: jax.Array  # [C, K + n_extra] bool: valid entries of θ_l
    theta_l0: jax.Array  # [C, K + n_extra] the initial θ_l (from the data alone)
    max_iter: int
    gtol: float

    @property
    def names(self) -> tuple:
        """The fitted global parameters, in the order of log θ_g (`global_names`)."""
        return global_names(self.model.kinetics)


def fit_model(start: PolymerParams) -> PolymerParams:
    """What a fit holds of `start`: kT, the rate law and ν, formation off (the fitted
    fields keep the defaults; `params_from_log` sets them)."""
    return PolymerParams(kT=start.kT, kinetics=start.kinetics, nu=start.nu, formation=False)


def params_from_log(log_g, model: PolymerParams):
    """PolymerParams (formation off) from the log global parameters, in `global_names`
    order, with the kT, kinetics and ν of the fit's `fit_model`; the other fields the
    paper's constants."""
    v = jnp.exp(log_g)
    values = {n: v[i] for i, n in enumerate(global_names(model.kinetics))}
    return PolymerParams(
        kT=model.kT, kinetics=model.kinetics, nu=model.nu, formation=False, **values
    )


def curve_globals(log_g, theta_l, n_peaks, kinetics, spread=1.0, layout=SHARED):
    """(the curve's own log θ_g, the prior of its per-curve globals) of one curve.

    Each log g_c of `layout.per_curve` (column `Layout.column` of theta_l) replaces
    log g in the curve's globals and has the prior N(log g, s²):
    0.5 ((log g_c - log g) / s)² + log s.
    """
    names = global_names(kinetics)
    spread = spread_array(layout, spread)
    log_c, prior = log_g, jnp.zeros(())
    for j, name in enumerate(layout.per_curve):
        i, s = names.index(name), spread[j]
        u = theta_l[layout.column(name, n_peaks)]
        log_c = log_c.at[i].set(u)
        prior = prior + 0.5 * ((u - log_g[i]) / s) ** 2 + jnp.log(s)
    return log_c, prior


def curve_loss_terms(log_g, theta_l, batch_c: CurveBatch, model, spread=1.0, layout=SHARED):
    """(force-curve loss, rupture NLL, prior of the per-curve globals) of one curve (no
    leading C axis).

    model: the fit's `fit_model` (`params_from_log`).
    theta_l = [log L_1..K, f_c (offset variants), log g_c for each of `layout.per_curve`].
    spread: s of each per-curve global, in `layout.per_curve` order (a scalar: the same
    for all); each log g_c has the prior N(log g, s²). The offset is a baseline of the
    measured force, not a tension: the rupture NLL sees the chain's own force.
    """
    k = batch_c.peak_mask.shape[0]
    log_la = theta_l[:k]
    offset = theta_l[k] if layout.offset else 0.0
    log_c, prior = curve_globals(log_g, theta_l, k, model.kinetics, spread, layout)
    params = params_from_log(log_c, model)
    la = jnp.where(batch_c.peak_mask, jnp.exp(log_la), 1.0 + 2.0 * batch_c.rupture_extension)
    fl = force_curve_loss(
        params,
        la,
        batch_c.rupture_extension,
        batch_c.peak_mask,
        batch_c.extension,
        batch_c.force - offset,
        batch_c.point_mask,
        batch_c.noise,
    )
    nll = rupture_nll(
        params,
        la,
        batch_c.rupture_extension,
        batch_c.peak_mask,
        batch_c.speed,
        batch_c.spring_constant,
        end_after_loops=layout.end_after_loops,
    )
    return fl, nll, prior


def curve_loss(
    log_g, theta_l, batch_c: CurveBatch, model, nll_weight=1.0, spread=1.0, layout=SHARED
):
    """Loss of one curve (the fields of `batch_c` without the leading C axis).

    nll_weight = 0: the force-curve loss alone (stage 1 of the fit: b and L_k);
    a traced weight, not a Python branch, so that every stage shares one compilation.
    """
    fl, nll, prior = curve_loss_terms(log_g, theta_l, batch_c, model, spread, layout)
    return fl + nll_weight * nll + prior


def _local_derivatives(f, v):
    """(gradient, Hessian) of the scalar f at v: one forward-over-reverse pass."""

    def grad_with_aux(v):
        g = jax.grad(f)(v)
        return g, g

    h, g = jax.jacfwd(grad_with_aux, has_aux=True)(v)
    return g, h


def prior_derivatives(log_g, theta_l_c, n_peaks, kinetics, spread, layout=SHARED):
    """(value, gradient, Hessian) of one curve's prior of its per-curve globals
    (`curve_globals`) in (log θ_g, θ_l): a few entries, differentiated whole."""
    n_g = log_g.shape[0]

    def prior(theta):
        return curve_globals(theta[:n_g], theta[n_g:], n_peaks, kinetics, spread, layout)[1]

    theta = jnp.concatenate([log_g, theta_l_c])
    return (prior(theta), *_local_derivatives(prior, theta))


def curve_derivatives(
    log_g, theta_l, batch_c: CurveBatch, model, nll_weight=1.0, spread=1.0, layout=SHARED
):
    """(loss, gradient, Hessian) of `curve_loss` of one curve in (log θ_g, θ_l), the
    derivatives assembled from the loss's structure.

    Each sample of the force-curve loss depends on three variables (log b of the curve,
    its segment's log L_k, the offset), each segment's rupture terms on the curve's own
    globals and its log L_k (`losses.segment_terms`), the prior on a few: every term's
    Hessian is taken in its own variables (3, n_g + 1) and added into the curve's at their
    columns. The same derivatives as `jax.hessian(curve_loss)` to rounding (test), at a
    fraction of the tangents (16 per sample for a curve of 9 peaks with an offset and b_c).
    """
    n_g, k = log_g.shape[0], batch_c.peak_mask.shape[0]
    n = n_g + theta_l.shape[0]
    names = global_names(model.kinetics)
    col_c = jnp.array(
        [n_g + layout.column(m, k) if m in layout.per_curve else i for i, m in enumerate(names)]
    )
    col_la = n_g + jnp.arange(k)
    col_offset = n_g + k if layout.offset else n  # n: a spare column, dropped at the end
    log_c, _ = curve_globals(log_g, theta_l, k, model.kinetics, spread, layout)
    log_la = theta_l[:k]
    offset = theta_l[k] if layout.offset else jnp.zeros(())
    mask = batch_c.peak_mask
    xr = batch_c.rupture_extension
    # padding peaks: any positive length, as in `curve_loss_terms` (their terms are 0)
    log_la_safe = jnp.where(mask, log_la, jnp.log1p(2.0 * xr))

    # the force-curve samples, in (log b, log L of the sample's segment, offset)
    seg = segment_index(batch_c.extension, xr, mask)
    idx = jnp.minimum(seg, k - 1)
    attached = seg < jnp.sum(mask)

    def sample(v, x, f, in_loss, att):
        params = params_from_log(log_c.at[0].set(v[0]), model)
        r = point_residuals(params, jnp.exp(v[1]), att, x, f - v[2], in_loss, batch_c.noise)
        return 0.5 * r**2

    v_pts = jnp.stack(
        [jnp.full(idx.shape, log_c[0]), log_la_safe[idx], jnp.full(idx.shape, offset)], -1
    )
    g_pts, h_pts = jax.vmap(
        lambda v, x, f, m, a: _local_derivatives(lambda u: sample(u, x, f, m, a), v)
    )(v_pts, batch_c.extension, batch_c.force, batch_c.point_mask, attached)
    one_hot = (idx[:, None] == jnp.arange(k)).astype(g_pts.dtype)  # [T, K]: sums per segment
    g_seg, h_seg = one_hot.T @ g_pts, jnp.einsum("tk,tab->kab", one_hot, h_pts)
    cols_pts = jnp.stack([jnp.full(k, col_c[0]), col_la, jnp.full(k, col_offset)], -1)  # [K, 3]

    # the rupture terms of each segment, in (the curve's log globals, its log L_k)
    roles = segment_roles(xr, mask)

    def segment(w, x_start, x_end, n_b, is_loop, is_end, valid):
        params = params_from_log(w[:n_g], model)
        survival, log_density = segment_terms(
            params, jnp.exp(w[n_g]), x_start, x_end, n_b, is_loop, is_end, valid,
            batch_c.speed, batch_c.spring_constant, layout.end_after_loops,
        )  # fmt: skip
        return nll_weight * (survival - log_density)

    w_seg = jnp.concatenate([jnp.broadcast_to(log_c, (k, n_g)), log_la_safe[:, None]], axis=1)
    g_nll, h_nll = jax.vmap(lambda w, *r: _local_derivatives(lambda u: segment(u, *r), w))(
        w_seg, roles[0], xr, *roles[1:], mask
    )
    cols_nll = jnp.concatenate([jnp.broadcast_to(col_c, (k, n_g)), col_la[:, None]], axis=1)

    grad = jnp.zeros(n + 1).at[cols_pts].add(g_seg).at[cols_nll].add(g_nll)
    hess = jnp.zeros((n + 1, n + 1))
    hess = hess.at[cols_pts[:, :, None], cols_pts[:, None, :]].add(h_seg)
    hess = hess.at[cols_nll[:, :, None], cols_nll[:, None, :]].add(h_nll)
    grad, hess = grad[:n], hess[:n, :n]
    if layout.per_curve:
        _, g_p, h_p = prior_derivatives(log_g, theta_l, k, model.kinetics, spread, layout)
        grad, hess = grad + g_p, hess + h_p
    # the value by the function the Newton trial steps are judged with (`total_loss`), so
    # that a step's acceptance compares like with like, not sums taken in another order
    value = curve_loss(log_g, theta_l, batch_c, model, nll_weight, spread, layout)
    return value, grad, hess


def total_loss(
    log_g,
    theta_l,
    batch: CurveBatch,
    model,
    nll_weight=1.0,
    spread=1.0,
    layout=SHARED,
    weights=None,
):
    """Σ over curves of weight x `curve_loss` (vmapped; weights default 1)."""
    per = jax.vmap(curve_loss, in_axes=(None, 0, 0, None, None, None, None))(
        log_g, theta_l, batch, model, nll_weight, spread, layout
    )
    return jnp.sum(per if weights is None else weights * per)


def _noise_estimate(force):
    """σ (pN) from first differences, robust to the few rupture drops (MAD)."""
    d = np.diff(force)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0))


def check_peaks(curve: AFMCurve, peaks, index):
    """The rupture extensions of curves[index] as a float array, checked against the curve."""
    p = np.asarray(peaks, dtype=float).ravel()
    if p.size == 0:
        return p
    if not np.all(np.isfinite(p)):
        raise ValueError(f"fit_afm: peaks[{index}] ({curve.name!r}) has non-finite extensions")
    if np.any(p <= 0) or np.any(np.diff(p) <= 0):
        raise ValueError(
            f"fit_afm: peaks[{index}] ({curve.name!r}) must be positive and strictly "
            f"increasing rupture extensions (nm), got {p.tolist()}"
        )
    if p[-1] > np.max(curve.extension):
        raise ValueError(
            f"fit_afm: peaks[{index}] ({curve.name!r}): rupture at {p[-1]:.4g} nm lies beyond "
            f"the curve's last extension {np.max(curve.extension):.4g} nm"
        )
    return p


def pack_curves(curves, peaks, *, speed, noise, fit_from, tail, spring_in_series, point_masks=None):
    """Pad curves and their rupture extensions into a `CurveBatch` (numpy -> jax).

    point_masks: per curve, the samples of the force-curve loss (bool [T]), in place
    of fit_from < x <= last rupture + tail.
    """
    n_t = max(len(c) for c in curves)
    n_k = max(len(p) for p in peaks)
    C = len(curves)
    x = np.zeros((C, n_t))
    f = np.zeros((C, n_t))
    pm = np.zeros((C, n_t), bool)
    xr = np.zeros((C, n_k))
    km = np.zeros((C, n_k), bool)
    sig = np.zeros(C)
    v = np.zeros(C)
    kc = np.full(C, np.inf)
    for i, (c, p) in enumerate(zip(curves, peaks, strict=True)):
        t = len(c)
        x[i, :t], f[i, :t] = c.extension, c.force
        if point_masks is None:
            pm[i, :t] = (c.extension > fit_from) & (c.extension <= p[-1] + tail)
        else:
            pm[i, :t] = point_masks[i]
        xr[i, : len(p)] = p
        xr[i, len(p) :] = p[-1] + 1.0 + np.arange(n_k - len(p))  # padding: finite, increasing
        km[i, : len(p)] = True
        if noise is None:
            sig[i] = _noise_estimate(c.force[pm[i, :t]])
        else:
            sig[i] = noise[i] if np.ndim(noise) else noise
        v[i] = c.speed if c.speed is not None else speed
        if spring_in_series and c.spring_constant is not None:
            kc[i] = c.spring_constant
    if np.any(~(sig > 0)):
        i = int(np.argmax(~(sig > 0)))
        raise ValueError(f"fit_afm: noise of curve {curves[i].name!r} is {sig[i]!r}; pass noise=")
    return CurveBatch(
        extension=jnp.asarray(x),
        force=jnp.asarray(f),
        point_mask=jnp.asarray(pm),
        rupture_extension=jnp.asarray(xr),
        peak_mask=jnp.asarray(km),
        noise=jnp.asarray(sig),
        speed=jnp.asarray(v),
        spring_constant=jnp.asarray(kc),
    )


def initial_available_lengths(batch: CurveBatch, params: PolymerParams, window=3.0):
    """L_k by inverting Eq. (1) at the mean force of the last `window` nm before each rupture."""
    x = np.asarray(batch.extension)
    f = np.asarray(batch.force)
    xr = np.asarray(batch.rupture_extension)
    f_k = np.zeros_like(xr)
    x_k = np.zeros_like(xr)
    for i in range(xr.shape[0]):
        for k in range(xr.shape[1]):
            sel = (x[i] > xr[i, k] - window) & (x[i] <= xr[i, k])
            if not np.any(sel):
                sel = np.abs(x[i] - xr[i, k]) == np.min(np.abs(x[i] - xr[i, k]))
            f_k[i, k] = max(float(np.mean(f[i, sel])), 5.0)
            x_k[i, k] = np.mean(x[i, sel])
    # one call for all peaks: an eager call per peak cost 0.15 s each (900 for CNGA1)
    z = np.asarray(wlc_extension(jnp.asarray(f_k), 1.0, params))
    return np.maximum(x_k / z, 1.02 * xr)


def make_problem(
    batch: CurveBatch, layout: Layout, start: PolymerParams, bounds, *, max_iter, gtol
):
    """The `Problem` of `batch` from the start parameters and the bounds of θ_g.

    bounds: {name: (lo, hi)} for every name of `global_names(start.kinetics)`. The L_k start from
    the data (`initial_available_lengths`), held to x_k/L_k in [Z_RUPTURE_MIN, z_reg];
    the offsets start at 0 and the log b_c at log b of `start`. Returns (problem,
    log θ_g of `start`).
    """
    names = global_names(start.kinetics)
    lo = jnp.log(jnp.array([bounds[n][0] for n in names]))
    hi = jnp.log(jnp.array([bounds[n][1] for n in names]))
    log_g0 = jnp.log(jnp.array([float(getattr(start, n)) for n in names]))
    if np.any(np.asarray(log_g0 < lo) | np.asarray(log_g0 > hi)):
        raise ValueError("fit_afm: the start parameters lie outside the bounds")
    xr = np.asarray(batch.rupture_extension)
    lo_la = np.log(xr / float(start.z_reg))
    hi_la = np.log(xr / Z_RUPTURE_MIN)
    log_la0 = np.clip(np.log(initial_available_lengths(batch, start)), lo_la, hi_la)
    n_c = xr.shape[0]
    extra_lo, extra_hi, extra0 = [], [], []
    if layout.offset:
        extra_lo.append(-OFFSET_BOUND)
        extra_hi.append(OFFSET_BOUND)
        extra0.append(0.0)
    for name in layout.per_curve:  # each log g_c within its global's bounds, from its start
        i = names.index(name)
        extra_lo.append(float(lo[i]))
        extra_hi.append(float(hi[i]))
        extra0.append(float(log_g0[i]))

    def with_extra(base, values):
        return jnp.asarray(np.concatenate([base, np.tile(values, (n_c, 1))], axis=1))

    problem = Problem(
        batch=batch,
        layout=layout,
        model=fit_model(start),
        lo=lo,
        hi=hi,
        lo_l=with_extra(lo_la, extra_lo),
        hi_l=with_extra(hi_la, extra_hi),
        free_l=with_extra(np.asarray(batch.peak_mask), [True] * layout.n_extra).astype(bool),
        theta_l0=with_extra(log_la0, extra0),
        max_iter=int(max_iter),
        gtol=float(gtol),
    )
    return problem, log_g0
