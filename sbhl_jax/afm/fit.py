"""Global fit of the polymer model to many AFM sawtooth curves (`sb.fit_afm`, SPEC 11).

Global parameters θ_g = (b, α0, Δx_f, α_e, Δx_e), fitted in log space within
bounds; per-curve nuisance parameters θ_l: the L_k (the available length of
each segment, i.e. the contour length between ruptures), one per peak, and, by
model variant (`VARIANTS`), a force baseline offset f_c per curve and/or a
persistence length b_c per curve drawn about a population mean (log-normal,
log b_c ~ N(log b, s²); "hierarchical": b is then the population median and the
spread s is fitted by Laplace-EM). The loss is the negative log-likelihood of the data:
  Σ_curves [ force-curve loss (Gaussian noise σ_c, ruptures at the observed
  extensions; `losses.force_curve_loss`) + rupture NLL (Bell first passage
  along the curve's own loading history; `losses.rupture_nll`) (+ the prior
  of log b_c) ],
vmapped over padded curves and minimised by damped Newton steps on the
block-arrow Hessian (`newton.arrow_newton`: exact per-curve (5 + K')² Hessians,
the θ_l eliminated by a Schur complement per curve), or by L-BFGS (optax,
`method="lbfgs"`, shared b only). Every curve's loss carries a weight (1 by
default): a bootstrap resample or a cross-validation fold is the same problem
with other weights, solved from the full fit's optimum in the same compilation
(`sbhl_jax.afm.uncertainty`). Covariances: the inverse of that Hessian at the
optimum, reduced to the five globals by the same Schur complements, and the
sandwich (robust) covariance clustered by curve, H⁻¹ (Σ_c s_c s_cᵀ) H⁻¹ with
s_c the profile score of curve c: the default, since the samples of one curve
are not independent (correlated noise, model error).
"""

from __future__ import annotations

import dataclasses
import functools
import time
import typing
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optax.tree_utils as otu

from .._validation import require_x64
from ..params import PolymerParams
from ..wlc import wlc_extension
from .curves import AFMCurve
from .losses import force_curve_loss, rupture_nll
from .newton import RESULTS, arrow_newton

#: The fitted global parameters, in the order of the log-space vector.
GLOBAL_NAMES = ("persistence_length", "alpha0", "dx_break", "alpha_end", "dx_end")

#: The covariance methods of `fit_afm(uncertainty=...)`.
UNCERTAINTY_METHODS = ("sandwich", "hessian", "bootstrap")

#: Default bounds (nm, 1/s): wide, physical ranges; a fit that ends on one says so.
DEFAULT_BOUNDS = {
    "persistence_length": (0.01, 10.0),
    "alpha0": (1e-10, 1e4),
    "dx_break": (0.01, 5.0),
    "alpha_end": (1e-10, 1e4),
    "dx_end": (0.01, 5.0),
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


class Layout(typing.NamedTuple):
    """Which per-curve parameters follow the L_k in θ_l: [log L_1..K, f_c?, log b_c?]."""

    offset: bool = False  # a force baseline offset f_c (pN) per curve
    hierarchical: bool = False  # log b_c per curve, prior N(log b, s²)

    @property
    def n_extra(self) -> int:
        return int(self.offset) + int(self.hierarchical)


#: The layout of the shared variant: the default of the loss functions.
SHARED = Layout()

#: The model variants of `fit_afm(variant=...)`.
VARIANTS = {
    "shared": SHARED,
    "offset": Layout(offset=True),
    "hierarchical": Layout(hierarchical=True),
    "hierarchical+offset": Layout(offset=True, hierarchical=True),
}

#: |f_c| bound (pN) of the per-curve force offset: a baseline residual, not a force scale.
OFFSET_BOUND = 200.0

#: Floor of the hierarchical spread s (log units): at s -> 0 the prior's curvature 1/s² diverges.
SPREAD_MIN = 1e-3

#: Laplace-EM of the spread: at most EM_MAX_ITER updates, stopped at |Δ log s| < EM_TOL.
EM_MAX_ITER = 40
EM_TOL = 1e-3


@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything a refit of the same curves needs (bootstrap, cross-validation)."""

    batch: CurveBatch
    layout: Layout
    kT: float
    lo: jax.Array  # [5] log bounds of θ_g
    hi: jax.Array
    lo_l: jax.Array  # [C, K + n_extra] bounds of θ_l
    hi_l: jax.Array
    free_l: jax.Array  # [C, K + n_extra] bool: valid entries of θ_l
    theta_l0: jax.Array  # [C, K + n_extra] the initial θ_l (from the data alone)
    max_iter: int
    gtol: float


@dataclasses.dataclass(frozen=True)
class AFMFitResult:
    """What `fit_afm` returns.

    params: the fitted PolymerParams (formation off; for a hierarchical variant
    b is the population median exp(μ)); uncertainty: per global parameter, the
    standard deviation of its natural log (≈ relative error) and the ± in its own
    unit, by the default method (`uncertainty_method`); covariances: 5x5 of the log
    global parameters by each method ("hessian", "sandwich", "bootstrap" when run);
    covariance: the Hessian one (the inverse information); report: numbers for
    the fit report (see `sbhl_jax.afm.report`); available_lengths /
    rupture_extensions: per fitted curve, L_k and x_k (nm); persistence_lengths,
    offsets: per fitted curve, b_c (nm) and f_c (pN); spread: s of log b_c
    (hierarchical variants; else None); names: the fitted curves; hessians: per
    fitted curve, the Hessian of its loss at the optimum in (log θ_g, θ_l).
    """

    params: PolymerParams
    uncertainty: dict
    report: dict
    available_lengths: list
    rupture_extensions: list
    names: list
    covariance: np.ndarray
    batch: CurveBatch = dataclasses.field(repr=False)
    hessians: np.ndarray | None = dataclasses.field(default=None, repr=False)
    variant: str = "shared"
    persistence_lengths: np.ndarray | None = None
    offsets: np.ndarray | None = None
    spread: float | None = None
    covariances: dict = dataclasses.field(default_factory=dict, repr=False)
    uncertainty_method: str = "hessian"
    theta_g: np.ndarray | None = dataclasses.field(default=None, repr=False)
    theta_l: np.ndarray | None = dataclasses.field(default=None, repr=False)
    problem: Problem | None = dataclasses.field(default=None, repr=False)

    def curve_params(self, i: int) -> PolymerParams:
        """The PolymerParams of fitted curve i (its own b_c in a hierarchical variant)."""
        if self.persistence_lengths is None:
            return self.params
        return eqx.tree_at(
            lambda p: p.persistence_length, self.params, float(self.persistence_lengths[i])
        )

    def model_force(self, i: int, extension=None):
        """Model force (pN) of fitted curve i at `extension` (nm; default: its data points),
        its baseline offset included."""
        from .losses import model_force

        b = self.batch
        x = b.extension[i] if extension is None else jnp.asarray(extension, dtype=float)
        la = jnp.asarray(self.available_lengths[i])
        xr = jnp.asarray(self.rupture_extensions[i])
        f = model_force(x, la, xr, jnp.ones(la.shape, bool), self.curve_params(i))
        off = 0.0 if self.offsets is None else float(self.offsets[i])
        return np.asarray(f) + off


def _params_from_log(log_g, kT):
    v = jnp.exp(log_g)
    return PolymerParams(
        kT=kT,
        persistence_length=v[0],
        alpha0=v[1],
        dx_break=v[2],
        alpha_end=v[3],
        dx_end=v[4],
        formation=False,
    )


def curve_loss_terms(log_g, theta_l, batch_c: CurveBatch, kT, spread=1.0, layout=SHARED):
    """(force-curve loss, rupture NLL, prior of log b_c) of one curve (no leading C axis).

    theta_l = [log L_1..K, f_c (offset variants), log b_c (hierarchical variants)].
    The offset is a baseline of the measured force, not a tension: the rupture NLL
    sees the chain's own force.
    """
    k = batch_c.peak_mask.shape[0]
    log_la = theta_l[:k]
    offset = theta_l[k] if layout.offset else 0.0
    if layout.hierarchical:
        u = theta_l[k + int(layout.offset)]
        params = _params_from_log(log_g.at[0].set(u), kT)
        prior = 0.5 * ((u - log_g[0]) / spread) ** 2 + jnp.log(spread)
    else:
        params = _params_from_log(log_g, kT)
        prior = jnp.zeros(())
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
    )
    return fl, nll, prior


def curve_loss(log_g, theta_l, batch_c: CurveBatch, kT, nll_weight=1.0, spread=1.0, layout=SHARED):
    """Loss of one curve (the fields of `batch_c` without the leading C axis).

    nll_weight = 0: the force-curve loss alone (stage 1 of the fit: b and L_k);
    a traced weight, not a Python branch, so that every stage shares one compilation.
    """
    fl, nll, prior = curve_loss_terms(log_g, theta_l, batch_c, kT, spread, layout)
    return fl + nll_weight * nll + prior


def total_loss(
    log_g, theta_l, batch: CurveBatch, kT, nll_weight=1.0, spread=1.0, layout=SHARED, weights=None
):
    """Σ over curves of weight x `curve_loss` (vmapped; weights default 1)."""
    per = jax.vmap(curve_loss, in_axes=(None, 0, 0, None, None, None, None))(
        log_g, theta_l, batch, kT, nll_weight, spread, layout
    )
    return jnp.sum(per if weights is None else weights * per)


def _noise_estimate(force):
    """σ (pN) from first differences, robust to the few rupture drops (MAD)."""
    d = np.diff(force)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / np.sqrt(2.0))


def _branch_points(prepared):
    """bool [T]: the samples of the rising branches with x > 0 (what `fit_per_peak` fits)."""
    x = prepared.curve.extension
    mask = np.zeros(x.shape, bool)
    for s, e in zip(prepared.peaks.branch_start, prepared.peaks.branch_end, strict=True):
        mask[int(s) : int(e) + 1] = True
    return mask & (x > 0.0)


def _check_peaks(curve: AFMCurve, peaks, index):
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


def _curve_hessians(log_g, theta_l, batch, kT, nll_weight=1.0, spread=1.0, layout=SHARED):
    """Per curve, the Hessian of its loss in (log θ_g, θ_l): [C, 5 + K', 5 + K']."""
    n_g = log_g.shape[0]

    def per_curve(theta_l_c, batch_c):
        def f(theta):
            return curve_loss(theta[:n_g], theta[n_g:], batch_c, kT, nll_weight, spread, layout)

        return jax.hessian(f)(jnp.concatenate([log_g, theta_l_c]))

    return jax.vmap(per_curve)(theta_l, batch)


def _curve_derivatives(
    log_g, theta_l, batch, kT, nll_weight=1.0, spread=1.0, layout=SHARED, weights=None
):
    """Per curve: loss [C], gradient [C, 5 + K'] and Hessian [C, 5 + K', 5 + K'] in (log θ_g, θ_l),
    each times the curve's weight.

    One forward-over-reverse pass (jacfwd of value_and_grad) gives all three.
    """
    n_g = log_g.shape[0]

    def per_curve(theta_l_c, batch_c):
        def f(theta):
            return curve_loss(theta[:n_g], theta[n_g:], batch_c, kT, nll_weight, spread, layout)

        def grad_with_value(theta):
            v, g = jax.value_and_grad(f)(theta)
            return g, (v, g)

        hess, (v, g) = jax.jacfwd(grad_with_value, has_aux=True)(
            jnp.concatenate([log_g, theta_l_c])
        )
        return v, g, hess

    v, g, h = jax.vmap(per_curve)(theta_l, batch)
    if weights is None:
        return v, g, h
    return weights * v, weights[:, None] * g, weights[:, None, None] * h


@functools.partial(jax.jit, static_argnames=("layout",))
def _newton_stage(
    log_g0,
    theta_l0,
    lo,
    hi,
    lo_l,
    hi_l,
    free_g,
    free_l,
    batch,
    kT,
    nll_weight,
    max_iter,
    gtol,
    weights=None,
    spread=1.0,
    *,
    layout=SHARED,
):
    """One stage of the fit by `arrow_newton`; every stage shares this one compilation.

    weights [C] (default 1): the curves' weights (a bootstrap resample, a fold);
    a curve of weight 0 has its θ_l held.
    """
    if weights is not None:
        free_l = free_l & (weights > 0.0)[:, None]
    return arrow_newton(
        lambda g, la: _curve_derivatives(g, la, batch, kT, nll_weight, spread, layout, weights),
        lambda g, la: total_loss(g, la, batch, kT, nll_weight, spread, layout, weights),
        log_g0,
        theta_l0,
        lo_g=lo,
        hi_g=hi,
        lo_l=lo_l,
        hi_l=hi_l,
        free_g=free_g,
        free_l=free_l,
        max_iter=max_iter,
        gtol=gtol,
    )


_hessians_jit = jax.jit(_curve_hessians, static_argnames=("layout",))


def _run_stage(problem: Problem, log_g, theta_l, weights, nll_weight, free_g, spread, free_l=None):
    st = _newton_stage(
        log_g,
        theta_l,
        problem.lo,
        problem.hi,
        problem.lo_l,
        problem.hi_l,
        jnp.asarray(free_g),
        problem.free_l if free_l is None else free_l,
        problem.batch,
        problem.kT,
        jnp.asarray(float(nll_weight)),
        jnp.asarray(problem.max_iter),
        jnp.asarray(problem.gtol),
        jnp.asarray(weights, dtype=float),
        jnp.asarray(float(spread)),
        layout=problem.layout,
    )
    jax.block_until_ready(st)  # dispatch is asynchronous: time the work, not the call
    return st


def _check_finite(stage, st):
    if not (
        np.all(np.isfinite(np.asarray(st.theta_g))) and np.all(np.isfinite(np.asarray(st.theta_l)))
    ):
        raise FloatingPointError(
            f"fit_afm: stage {stage} of the fit ended with non-finite parameters "
            f"(log θ_g = {np.asarray(st.theta_g).tolist()}); check the peaks and the start values"
        )


def _free_locals(problem: Problem, theta_l, weights=None):
    """bool [C, K']: valid θ_l entries not held at a bound (of curves with weight > 0)."""
    t = np.asarray(theta_l)
    at = (t <= np.asarray(problem.lo_l) + 1e-9) | (t >= np.asarray(problem.hi_l) - 1e-9)
    free = np.asarray(problem.free_l) & ~at
    if weights is not None:
        free &= np.asarray(weights)[:, None] > 0
    return free


def _em_spread(problem: Problem, st, weights, n_g=5):
    """Laplace-EM update of s: s² = Σ w_c [(u_c - μ)² + v_c] / Σ w_c, v_c = Var(u_c | data)
    from the curve's local Hessian (the prior's 1/s² included)."""
    k = problem.batch.peak_mask.shape[1]
    iu = k + int(problem.layout.offset)
    w = np.asarray(weights, dtype=float)
    h = np.asarray(st.hess)[:, n_g:, n_g:]
    free = _free_locals(problem, st.theta_l, w)
    u = np.asarray(st.theta_l)[:, iu]
    mu = float(np.asarray(st.theta_g)[0])
    num, den = 0.0, 0.0
    for c in np.nonzero(w > 0)[0]:
        f = free[c]
        if not f[iu]:
            v = 0.0
        else:
            a = h[c][np.ix_(f, f)] / w[c]
            v = float(np.linalg.inv(a)[int(np.sum(f[:iu])), int(np.sum(f[:iu]))])
        num += w[c] * ((u[c] - mu) ** 2 + v)
        den += w[c]
    if not num / den >= 0.0:  # a local Hessian that is not positive definite: no optimum
        return float("nan")
    return max(float(np.sqrt(num / den)), SPREAD_MIN)


def _locals_name(layout: Layout) -> str:
    """The per-curve parameters of a variant, in words (progress messages)."""
    return (
        "the L_k"
        + (", offsets f_c" if layout.offset else "")
        + (", b_c" if layout.hierarchical else "")
    )


def _say_stage(say, what, st, gtol, seconds):
    """One progress message of a finished Newton stage: loss, scaled gradient norm, outcome."""
    say(
        f"{what}: loss {float(jnp.sum(st.value)):.6g}, |scaled gradient| "
        f"{float(st.grad_norm):.3g} (gtol {gtol}), {int(st.n_iter)} iterations, "
        f"{RESULTS(int(st.result)).message.split(':')[0]} ({seconds:.1f} s)"
    )


def solve(problem: Problem, log_g, theta_l, weights=None, spread=0.3, *, stage1=True, say=None):
    """The fit of `problem` from (log_g, theta_l) with curve weights (default 1).

    stage 1 (stage1=True): b and the θ_l from the force curves alone; stage 2:
    everything; hierarchical variants then alternate stage 2 with the Laplace-EM
    update of the spread s. say: None, or a function of one progress message per
    stage (and EM update). Returns (state, spread, iterations of stage 1, of the rest,
    seconds of stage 1, EM updates).
    """
    c = problem.batch.peak_mask.shape[0]
    weights = np.ones(c) if weights is None else np.asarray(weights, dtype=float)
    t0 = time.perf_counter()
    n1 = 0
    locals_ = _locals_name(problem.layout)
    if stage1:
        s1 = _run_stage(
            problem, log_g, theta_l, weights, 0.0, [True, False, False, False, False], spread
        )
        _check_finite(1, s1)
        log_g, theta_l, n1 = s1.theta_g, s1.theta_l, int(s1.n_iter)
        if say is not None:
            _say_stage(
                say,
                f"stage 1 (b and {locals_}, force curves only; compilation included)",
                s1,
                problem.gtol,
                time.perf_counter() - t0,
            )
    t1 = time.perf_counter() - t0
    st = _run_stage(problem, log_g, theta_l, weights, 1.0, [True] * 5, spread)
    _check_finite(2, st)
    n2, n_em = int(st.n_iter), 0
    if say is not None:
        _say_stage(
            say,
            f"stage 2 (all parameters: the 5 globals and {locals_}; force curves and ruptures"
            f"{f', spread s = {spread:.3g} held' if problem.layout.hierarchical else ''})",
            st,
            problem.gtol,
            time.perf_counter() - t0 - t1,
        )
    if problem.layout.hierarchical:
        for n_em in range(1, EM_MAX_ITER + 1):
            t_em = time.perf_counter()
            new = _em_spread(problem, st, weights)
            if not np.isfinite(new):
                # the θ_l are not at a local optimum (e.g. an unconverged stage 2): s stays
                if say is not None:
                    say(
                        f"spread EM update {n_em}: no update (the per-curve Hessians are not "
                        f"positive definite: not at an optimum); s = {spread:.4g} kept"
                    )
                n_em -= 1
                break
            done = abs(np.log(new / spread)) < EM_TOL
            spread = new
            st = _run_stage(problem, st.theta_g, st.theta_l, weights, 1.0, [True] * 5, spread)
            _check_finite(2, st)
            n2 += int(st.n_iter)
            if say is not None:
                _say_stage(
                    say,
                    f"spread EM update {n_em} (s = {spread:.4g}, then stage 2 again"
                    f"{', |Δ log s| below tolerance' if done else ''})",
                    st,
                    problem.gtol,
                    time.perf_counter() - t_em,
                )
            if done:
                break
    return st, float(spread), n1, n2, t1, n_em


def _reduce(h_c, g_c, free, n_g):
    """Schur complement of one curve's locals: (H_gg - B A⁻¹ Bᵀ, g_g - B A⁻¹ g_l)."""
    h_gg, g_g = h_c[:n_g, :n_g], g_c[:n_g]
    if not free.any():
        return h_gg, g_g
    b = h_c[:n_g, n_g:][:, free]
    a = h_c[n_g:, n_g:][free][:, free]
    sol = np.linalg.solve(a, np.concatenate([b.T, g_c[n_g:][free][:, None]], axis=1))
    return h_gg - b @ sol[:, :n_g], g_g - b @ sol[:, n_g]


def _covariance_from_hessians(h, free_l, n_g=5):
    """Cov of log θ_g from per-curve Hessians h [C, n_g + K, n_g + K].

    The free θ_l (free_l [C, K]: valid entries not held at a bound) are eliminated by a
    Schur complement per curve; the others are held fixed. Returns (cov, information).
    """
    h = np.asarray(h)
    total = np.zeros((n_g, n_g))
    for h_c, free in zip(h, np.asarray(free_l), strict=True):
        total += _reduce(h_c, np.zeros(h_c.shape[0]), free, n_g)[0]
    return np.linalg.inv(total), total


def sandwich_covariance(h, g, free_l, n_g=5, correction="jackknife"):
    """Sandwich covariance of log θ_g clustered by curve (Liang & Zeger 1986).

    S = Σ_c S_c, S_c = (H_gg - B A⁻¹ Bᵀ)_c: the information with each curve's θ_l
    profiled out (Schur complement); s_c = g_g - B A⁻¹ g_l: the profile score of curve c.
    correction "cr1": S⁻¹ M S⁻¹ with M = C/(C-1) Σ_c s_c s_cᵀ (the plain robust
    estimator, biased low with few curves: each curve pulls the fit towards itself);
    "cr2" (Bell & McCaffrey 2002): each score scaled by (I - P_c)^(-1/2), P_c =
    S^(-1/2) S_c S^(-1/2) the leverage of curve c; "jackknife" (the default, CR3;
    MacKinnon & White 1985, Cameron & Miller 2015 §VI): the one-step delete-one-curve
    jackknife, (C-1)/C Σ_c (d_c - d̄)(d_c - d̄)ᵀ with d_c = (S - S_c)⁻¹ s_c the Newton
    shift of θ_g when curve c is left out, i.e. scores scaled by (I - P_c)^(-1).
    On 40 replicate sets of 12 synthetic curves with correlated noise and model error
    its 68 % intervals cover 55-72 % per parameter (CR2 50-62 %, CR1 42-55 %;
    experiments/afm_coverage.py). Against exact leave-one-curve-out refits it agrees
    within 10 % for b, α0, Δx_f and is larger for α_e, Δx_e (one event per curve:
    leaving a curve out moves them non-linearly; tests). The meat has rank <= C - 1:
    with C <= n_g curves the result is singular (the caller falls back).
    """
    h, g = np.asarray(h), np.asarray(g)
    s_tot = np.zeros((n_g, n_g))
    infos, scores = [], []
    for h_c, g_c, free in zip(h, g, np.asarray(free_l), strict=True):
        s_c, sc = _reduce(h_c, g_c, free, n_g)
        s_tot += s_c
        infos.append(s_c)
        scores.append(sc)
    scores = np.asarray(scores)
    c = scores.shape[0]
    if correction == "cr1":
        scores = scores - scores.mean(axis=0)  # Σ s_c = 0 at the optimum, to the gtol
        meat = scores.T @ scores * (c / max(c - 1, 1))
        s_inv = np.linalg.inv(s_tot)
        return s_inv @ meat @ s_inv
    if correction not in ("cr2", "jackknife"):
        raise ValueError(
            f"sandwich_covariance: correction must be 'cr1', 'cr2' or 'jackknife', got {correction!r}"
        )
    if correction == "jackknife":
        d = np.stack(
            [np.linalg.solve(s_tot - s_c, sc) for s_c, sc in zip(infos, scores, strict=True)]
        )
        d = d - d.mean(axis=0)
        return d.T @ d * ((c - 1) / c)
    # CR2: in coordinates where S = I, the leverage of curve c is P_c = S^-1/2 S_c S^-1/2
    # (Σ P_c = I) and its score is scaled by (I - P_c)^-1/2
    w, v = np.linalg.eigh(s_tot)
    root_inv = v @ np.diag(w**-0.5) @ v.T
    meat = np.zeros((n_g, n_g))
    for s_c, sc in zip(infos, scores, strict=True):
        p_c = root_inv @ s_c @ root_inv
        lw, lv = np.linalg.eigh(np.eye(n_g) - p_c)
        adj = lv @ np.diag(np.clip(lw, 1e-6, None) ** -0.5) @ lv.T
        z = adj @ (root_inv @ sc)
        meat += np.outer(z, z)
    return root_inv @ meat @ root_inv


def _global_covariance(log_g, log_la, batch, kT, free_l=None):
    """Cov of log θ_g: inverse of the Hessian with the L_k eliminated (Schur complement)."""
    h = _hessians_jit(log_g, log_la, batch, kT, jnp.asarray(1.0))
    free_l = batch.peak_mask if free_l is None else free_l
    return _covariance_from_hessians(h, free_l, log_g.shape[0])


@jax.jit
def _minimise(
    log_g0, log_la0, d_g, d_l, lo, hi, lo_l, hi_l, batch, kT, max_iter, gtol, nll_weight, la_free
):
    """L-BFGS (optax) in log space, diagonally preconditioned; log θ_g clipped to [lo, hi].

    The variables are scaled by d = sqrt|diag H| at the start (d_g, d_l), so that a unit step
    is about one standard error for every parameter: the L_k (hundreds of points
    each) and the Bell parameters (a few events each) differ in curvature by
    ~1e4, which plain L-BFGS crosses slowly. gtol applies to the scaled gradient.
    la_free = 0 keeps the L_k fixed (only θ_g moves); 1 frees them; log L_k clipped to
    [lo_l, hi_l].
    """

    def loss(u):
        u_g, u_l = u
        u_l = la_free * u_l + (1.0 - la_free) * jax.lax.stop_gradient(u_l)
        return total_loss(
            jnp.clip(u_g / d_g, lo, hi), jnp.clip(u_l / d_l, lo_l, hi_l), batch, kT, nll_weight
        )

    opt = optax.lbfgs()  # zoom line search: a backtracking one stalled in stage 3
    value_and_grad = optax.value_and_grad_from_state(loss)
    u0 = (log_g0 * d_g, log_la0 * d_l)

    def step(carry):
        u, state = carry
        value, grad = value_and_grad(u, state=state)
        updates, state = opt.update(grad, state, u, value=value, grad=grad, value_fn=loss)
        return optax.apply_updates(u, updates), state

    def cond(carry):
        _, state = carry
        n = otu.tree_get(state, "count")
        g = otu.tree_get(state, "grad")
        return (n == 0) | ((n < max_iter) & (otu.tree_norm(g) > gtol))

    u, state = jax.lax.while_loop(cond, step, (u0, opt.init(u0)))
    u_g, u_l = u
    return (
        jnp.clip(u_g / d_g, lo, hi),
        jnp.clip(u_l / d_l, lo_l, hi_l),
        otu.tree_get(state, "value"),
        otu.tree_get(state, "count"),
    )


def _progress_writer(progress):
    """`progress` of `fit_afm` as a function of one message (True: lines on stderr)."""
    if callable(progress):
        return progress
    if progress:
        import sys

        def write(msg):
            sys.stderr.write(f"fit_afm: {msg}\n")
            sys.stderr.flush()

        return write
    return lambda msg: None


def fit_afm(
    curves,
    peaks=None,
    *,
    start: PolymerParams | None = None,
    speed: float = 500.0,
    noise: float | None = None,
    bounds: dict | None = None,
    fit_from: float = 0.0,
    tail: float = 20.0,
    spring_in_series: bool = False,
    max_iter: int = 500,
    gtol: float = 1e-3,
    method: str = "newton",
    points: str = "curve",
    variant: str = "shared",
    uncertainty: str = "sandwich",
    n_bootstrap: int = 200,
    cv_folds: int = 0,
    seed: int = 0,
    progress=False,
) -> AFMFitResult:
    """Fit b, α0, Δx_f, α_e, Δx_e (and each curve's L_k) to AFM sawtooth curves.

    curves: list of `AFMCurve` (extension nm from the contact point, force pN)
    with `peaks`: per curve, the rupture extensions (nm, increasing; the last is
    the detachment); or, with peaks=None, raw curves or `PreparedCurve`s, which
    `sbhl_jax.afm.preprocess` prepares (contact, baseline, peaks, noise σ). A
    curve with no peaks is skipped with a warning and counted in the report. start: the initial
    parameters (default: the paper's). speed: nm/s where a curve does not say
    (the rates scale with it: only α/v is identifiable). noise: σ in pN, or None
    to estimate it per curve. fit_from: nm, points at smaller extension (the
    contact region) are left out; tail: nm past the last rupture kept in the
    loss. spring_in_series: include each curve's cantilever in the loading rate.
    method: "newton" (damped Newton on the exact block-arrow Hessian, `newton.arrow_newton`;
    max_iter trial steps per stage) or "lbfgs" (optax L-BFGS, max_iter per stage);
    both stop at a scaled gradient below gtol. points: the samples of the force-curve
    loss: "curve", every sample with fit_from < x <= last rupture + tail (contact region,
    plateaus and tail included); "branches" (prepared curves only), the rising branches
    with x > 0, the samples `fit_per_peak` fits. variant: the model (`VARIANTS`): "shared"
    (one b), "offset" (a force baseline offset per curve), "hierarchical" (b_c per curve,
    log-normal about the fitted median b with fitted spread s), "hierarchical+offset".
    uncertainty: the method behind `.uncertainty` and the report's ±: "sandwich" (robust,
    clustered by curve; the default; the Hessian's where there are fewer curves than 6),
    "hessian", or "bootstrap" (n_bootstrap resamples of whole curves, each refit
    warm-started; `progress` draws a bar). cv_folds: K > 1 adds the K-fold cross-validated
    predictive check over curves (`uncertainty.cross_validate`) to the report; seed: its
    folds' and the bootstrap's random numbers. Every curve's own `speed` is used where it
    has one: curves at several pulling speeds are fitted together. progress: True (stage
    messages on stderr) or a callable taking each message: preprocessing, each stage (what
    it fits, its loss, scaled gradient norm, iterations and time), the spread's EM, the
    covariances, the bootstrap (with a bar) and the cross-validation, the report. A fit
    that did not converge warns, and its uncertainties by every method are NaN with
    `available` False (a Hessian, sandwich or bootstrap about a point that is not the
    optimum says nothing about them); the bootstrap and the cross-validation, refits from
    that point, are then skipped (noted in the report).
    """
    require_x64()
    say = _progress_writer(progress)
    if method not in ("newton", "lbfgs"):
        raise ValueError(f"fit_afm: method must be 'newton' or 'lbfgs', got {method!r}")
    if variant not in VARIANTS:
        raise ValueError(f"fit_afm: variant must be one of {sorted(VARIANTS)}, got {variant!r}")
    if method == "lbfgs" and variant != "shared":
        raise ValueError("fit_afm: method='lbfgs' fits only variant='shared'")
    if uncertainty not in UNCERTAINTY_METHODS:
        raise ValueError(
            f"fit_afm: uncertainty must be one of {UNCERTAINTY_METHODS}, got {uncertainty!r}"
        )
    if uncertainty == "bootstrap" and not n_bootstrap >= 2:
        raise ValueError(f"fit_afm: n_bootstrap must be >= 2, got {n_bootstrap!r}")
    if cv_folds == 1 or cv_folds < 0:
        raise ValueError(f"fit_afm: cv_folds must be 0 (off) or >= 2, got {cv_folds!r}")
    layout = VARIANTS[variant]
    t_start = time.perf_counter()
    curves = list(curves)
    if not curves:
        raise ValueError("fit_afm: no curves given")
    from .preprocess import PreparedCurve, prepare_curve

    if points not in ("curve", "branches"):
        raise ValueError(f"fit_afm: points must be 'curve' or 'branches', got {points!r}")
    if points == "branches" and peaks is not None:
        raise ValueError("fit_afm: points='branches' needs peaks=None (prepared curves)")
    curve_noise = None
    curve_points = None
    if peaks is None:
        # preprocessing (sbhl_jax.afm.preprocess): contact point, baseline, peaks
        raw = sum(not isinstance(c, PreparedCurve) for c in curves)
        if raw:  # curves prepared already (`prepare_curves`, `sbhl fit`) need no message
            say(f"preprocessing {raw} curves (contact point, baseline, peaks)")
        prepared = [c if isinstance(c, PreparedCurve) else prepare_curve(c) for c in curves]
        curves = [pc.curve for pc in prepared]
        # the raw maximum of each rising branch: the last sample before the drop
        peaks = [pc.curve.extension[pc.peaks.branch_end] for pc in prepared]
        curve_noise = [pc.noise for pc in prepared]
        if points == "branches":
            curve_points = [_branch_points(pc) for pc in prepared]
    for i, c in enumerate(curves):
        if not isinstance(c, AFMCurve):
            raise TypeError(
                f"fit_afm: curves[{i}] is a {type(c).__name__}, not an AFMCurve or PreparedCurve"
            )
    if len(peaks) != len(curves):
        raise ValueError(f"fit_afm: {len(peaks)} peak lists for {len(curves)} curves")
    if not speed > 0:
        raise ValueError(f"fit_afm: speed must be > 0 nm/s, got {speed!r}")
    if noise is not None and not noise > 0:
        raise ValueError(f"fit_afm: noise must be > 0 pN or None, got {noise!r}")
    bounds = {**DEFAULT_BOUNDS, **(bounds or {})}
    unknown = set(bounds) - set(GLOBAL_NAMES)
    if unknown:
        raise ValueError(f"fit_afm: bounds for unknown parameters {sorted(unknown)}")
    start = PolymerParams(formation=False) if start is None else start
    kT = float(start.kT)

    kept, kept_peaks, kept_noise, kept_points, skipped = [], [], [], [], []
    for i, (c, p) in enumerate(zip(curves, peaks, strict=True)):
        p = _check_peaks(c, p, i)
        if p.size == 0:
            warnings.warn(f"fit_afm: curve {c.name!r} has no peaks; skipped", stacklevel=2)
            skipped.append(c.name)
        else:
            kept.append(c)
            kept_peaks.append(p)
            if curve_noise is not None and noise is None:
                kept_noise.append(curve_noise[i])
            if curve_points is not None:
                kept_points.append(curve_points[i])
    if not kept:
        raise ValueError(f"fit_afm: none of the {len(curves)} curves has peaks")

    batch = pack_curves(
        kept,
        kept_peaks,
        speed=speed,
        noise=kept_noise if kept_noise else noise,
        fit_from=fit_from,
        tail=tail,
        spring_in_series=spring_in_series,
        point_masks=kept_points if curve_points is not None else None,
    )
    lo = jnp.log(jnp.array([bounds[n][0] for n in GLOBAL_NAMES]))
    hi = jnp.log(jnp.array([bounds[n][1] for n in GLOBAL_NAMES]))
    log_g0 = jnp.log(jnp.array([float(getattr(start, n)) for n in GLOBAL_NAMES]))
    if np.any(np.asarray(log_g0 < lo) | np.asarray(log_g0 > hi)):
        raise ValueError("fit_afm: the start parameters lie outside the bounds")
    xr = np.asarray(batch.rupture_extension)
    lo_la = np.log(xr / float(start.z_reg))
    hi_la = np.log(xr / Z_RUPTURE_MIN)
    log_la0 = np.clip(np.log(initial_available_lengths(batch, start)), lo_la, hi_la)
    n_c, n_k = xr.shape
    extra_lo, extra_hi, extra0 = [], [], []
    if layout.offset:
        extra_lo.append(-OFFSET_BOUND)
        extra_hi.append(OFFSET_BOUND)
        extra0.append(0.0)
    if layout.hierarchical:
        extra_lo.append(float(lo[0]))
        extra_hi.append(float(hi[0]))
        extra0.append(float(log_g0[0]))

    def with_extra(base, values):
        return jnp.asarray(np.concatenate([base, np.tile(values, (n_c, 1))], axis=1))

    problem = Problem(
        batch=batch,
        layout=layout,
        kT=kT,
        lo=lo,
        hi=hi,
        lo_l=with_extra(lo_la, extra_lo),
        hi_l=with_extra(hi_la, extra_hi),
        free_l=with_extra(np.asarray(batch.peak_mask), [True] * layout.n_extra).astype(bool),
        theta_l0=with_extra(log_la0, extra0),
        max_iter=int(max_iter),
        gtol=float(gtol),
    )
    lo_l, hi_l = problem.lo_l, problem.hi_l
    log_la0 = jnp.asarray(log_la0)

    def check(stage, log_g, log_la):
        if not (np.all(np.isfinite(np.asarray(log_g))) and np.all(np.isfinite(np.asarray(log_la)))):
            raise FloatingPointError(
                f"fit_afm: stage {stage} of the fit ended with non-finite parameters "
                f"(log θ_g = {np.asarray(log_g).tolist()}); check the peaks and the start values"
            )

    # stage 1: b and the L_k from the force curves alone. From a start far off,
    # the initial L_k put ruptures near the pole of Eq. (1), where the Bell
    # factors are astronomical (capped at e^200); the shapes fix that first.
    # Stage 2: everything from there: Newton steps on the exact Hessian need no
    # separate stage for the Bell parameters (L-BFGS did, see below).
    spread = None
    if method == "newton":
        say(
            f"fitting {len(kept)} curves, {int(np.asarray(batch.peak_mask).sum())} peaks, "
            f"variant {variant}: damped Newton, 2 stages"
            f"{' then the spread s by Laplace-EM' if layout.hierarchical else ''} "
            "(the first compiles, ~5-10 s)"
        )
        st, spread, n_iter1, n_iter, t1, n_em = solve(problem, log_g0, problem.theta_l0, say=say)
        log_g, theta_l = st.theta_g, st.theta_l
        log_la = theta_l[:, :n_k]
        loss = float(jnp.sum(st.value))
        outcome = RESULTS(int(st.result))
        converged = outcome == RESULTS.successful
        if not converged:
            warnings.warn(
                f"fit_afm: {outcome.message} (|scaled gradient| = {float(st.grad_norm):.3g}, "
                f"gtol = {gtol})",
                stacklevel=2,
            )
        hess, grad = st.hess, st.grad
        optimiser = {
            "method": "newton",
            "result": outcome.message,
            "grad_norm": float(st.grad_norm),
            "seconds_stage": [t1, time.perf_counter() - t_start - t1],
            "em_updates": n_em,
        }
        if not layout.hierarchical:
            spread = None
    else:

        def run(log_g, log_la, nll_weight, la_free):
            w = jnp.asarray(nll_weight)
            h = _hessians_jit(log_g, log_la, batch, kT, w)
            diag = jnp.abs(jnp.diagonal(h, axis1=-2, axis2=-1))
            d_g = jnp.sqrt(jnp.maximum(jnp.sum(diag[:, :5], axis=0), 1.0))
            d_l = jnp.sqrt(jnp.maximum(diag[:, 5:], 1.0))
            return _minimise(
                log_g,
                log_la,
                d_g,
                d_l,
                lo,
                hi,
                lo_l,
                hi_l,
                batch,
                kT,
                jnp.asarray(max_iter),
                jnp.asarray(gtol),
                w,
                jnp.asarray(la_free),
            )

        say(
            f"fitting {len(kept)} curves, {int(np.asarray(batch.peak_mask).sum())} peaks: "
            "L-BFGS, 3 stages (the first compiles)"
        )
        t_prev = [time.perf_counter()]

        def said(stage, what, loss_s, n):
            now = time.perf_counter()
            say(
                f"stage {stage} ({what}): loss {float(loss_s):.6g}, {int(n)} iterations "
                f"({now - t_prev[0]:.1f} s)"
            )
            t_prev[0] = now

        log_g1, log_la, loss1, n_iter1 = run(log_g0, log_la0, 0.0, 1.0)
        check(1, log_g1, log_la)
        said(1, "b and the L_k, force curves only", loss1, n_iter1)
        log_g1 = log_g0.at[0].set(log_g1[0])
        # stage 2: the global parameters with the L_k held (a well-conditioned 5-d
        # problem: all L_k free from a far start, L-BFGS ran its Bell parameters
        # onto the bounds); stage 3: everything, from there (the optimum the
        # Hessian needs).
        log_g2, _, loss2, n_iter2 = run(log_g1, log_la, 1.0, 0.0)
        check(2, log_g2, log_la)
        said(2, "the global parameters, the L_k held; force curves and ruptures", loss2, n_iter2)
        log_g, log_la, loss, n_iter = run(log_g2, log_la, 1.0, 1.0)
        check(3, log_g, log_la)
        said(3, "all parameters, force curves and ruptures", loss, n_iter)
        theta_l = log_la
        n_iter1, n_iter, loss = int(n_iter1 + n_iter2), int(n_iter), float(loss)
        converged = n_iter < max_iter
        grad_fn = jax.jit(
            jax.vmap(jax.grad(lambda t, bc: curve_loss(t[:5], t[5:], bc, kT)), in_axes=(0, 0))
        )
        hess = _hessians_jit(log_g, log_la, batch, kT, jnp.asarray(1.0))
        grad = grad_fn(jnp.concatenate([jnp.tile(log_g, (n_c, 1)), log_la], axis=1), batch)
        optimiser = {"method": "lbfgs"}
    t_fit = time.perf_counter() - t_start
    theta_np = np.asarray(theta_l)
    free_loc = _free_locals(problem, theta_np)
    la_at_bound = np.asarray(batch.peak_mask) & ~free_loc[:, :n_k]
    n_g = len(GLOBAL_NAMES)
    notes = []
    if n_c <= n_g:
        notes.append(
            f"sandwich covariance not available: {n_c} curves for {n_g} global "
            "parameters (its curve-clustered meat has rank <= C - 1)"
        )
    methods = ["hessian"] + (["sandwich", "sandwich_cr1", "sandwich_cr2"] if n_c > n_g else [])
    if converged:
        say(f"covariances of the log parameters: {', '.join(methods)}")
        cov_h, _ = _covariance_from_hessians(hess, free_loc, n_g)
        covariances = {"hessian": cov_h}
        if n_c > n_g:
            covariances["sandwich"] = sandwich_covariance(hess, grad, free_loc, n_g)
            for corr in ("cr1", "cr2"):
                covariances[f"sandwich_{corr}"] = sandwich_covariance(
                    hess, grad, free_loc, n_g, correction=corr
                )
    else:
        # a Hessian (or a sandwich, or refits) about a point that is not the optimum is no
        # covariance: every method is unavailable, NaN, not a misleading ±
        say("no covariances: the fit did not converge (uncertainties unavailable)")
        cov_h = np.full((n_g, n_g), np.nan)
        covariances = {m: cov_h.copy() for m in methods}
        notes.append("not converged: uncertainties by every method unavailable")
    params = _params_from_log(log_g, kT)
    params = jax.tree_util.tree_map(lambda a: float(a) if isinstance(a, jax.Array) else a, params)
    km = np.asarray(batch.peak_mask)
    la = np.exp(theta_np[:, :n_k])
    available_lengths = [la[i, km[i]] for i in range(len(kept))]
    rupture_extensions = [xr[i, km[i]] for i in range(len(kept))]
    offsets = theta_np[:, n_k] if layout.offset else None
    b_c = np.exp(theta_np[:, n_k + int(layout.offset)]) if layout.hierarchical else None

    from .report import fit_report
    from .uncertainty import bootstrap, cross_validate, uncertainty_table

    result = AFMFitResult(
        params=params,
        uncertainty={},
        report={},
        available_lengths=available_lengths,
        rupture_extensions=rupture_extensions,
        names=[c.name for c in kept],
        covariance=cov_h,
        batch=batch,
        hessians=np.asarray(hess),
        variant=variant,
        persistence_lengths=b_c,
        offsets=offsets,
        spread=spread,
        covariances=covariances,
        theta_g=np.asarray(log_g),
        theta_l=theta_np,
        problem=problem,
    )
    boot = None
    if uncertainty == "bootstrap" and not converged:
        covariances["bootstrap"] = np.full((n_g, n_g), np.nan)
        notes.append("bootstrap skipped: its refits would start from a fit that did not converge")
        say("bootstrap skipped: the fit did not converge")
    elif uncertainty == "bootstrap":
        say(
            f"bootstrap: {n_bootstrap} resamples of whole curves, each refit from the optimum "
            "(stage 2 only)"
        )
        boot = bootstrap(result, n_bootstrap, seed=seed, progress=progress)
        covariances["bootstrap"] = boot["covariance"]
        say(
            f"bootstrap: {boot['n_resamples']} resamples, {boot['n_not_converged']} not "
            f"converged ({boot['seconds']:.1f} s)"
        )
    method_used = uncertainty
    if uncertainty not in covariances:
        method_used = "hessian"
        notes.append(f"uncertainty: {uncertainty!r} not available, the Hessian's is reported")
    at_bound = (np.asarray(log_g) <= np.asarray(lo) + 1e-9) | (
        np.asarray(log_g) >= np.asarray(hi) - 1e-9
    )
    result = dataclasses.replace(
        result,
        uncertainty=uncertainty_table(
            covariances[method_used], np.asarray(log_g), at_bound, available=bool(converged)
        ),
        uncertainty_method=method_used,
    )
    cv = None
    if cv_folds and not converged:
        notes.append(
            "cross-validation skipped: its refits would start from a fit that did not converge"
        )
        say("cross-validation skipped: the fit did not converge")
    elif cv_folds:
        say(
            f"cross-validation: {cv_folds} folds of curves, the held-out ruptures' PIT "
            "(a refit per fold)"
        )
        cv = cross_validate(result, cv_folds, seed=seed)
        say(
            f"cross-validation: KS D = {cv['ks'][0]:.3f}, p = {cv['ks'][1]:.3g} over "
            f"{cv['pit'].size} held-out ruptures, {cv['n_not_converged']} fold refit(s) not "
            f"converged ({cv['seconds']:.1f} s)"
        )
    say("report: residuals and rupture-force statistics")
    report = fit_report(
        result,
        n_iter=n_iter,
        n_iter_stage1=n_iter1,
        loss=loss,
        seconds=time.perf_counter() - t_start,
        seconds_fit=t_fit,
        skipped=skipped,
        start=start,
        max_iter=max_iter,
        converged=bool(converged),
        optimiser={
            **optimiser,
            "points": points,
            "n_available_lengths_at_bound": int(la_at_bound.sum()),
            "available_lengths_at_bound": [
                [kept[i].name, int(k)] for i, k in zip(*np.nonzero(la_at_bound), strict=True)
            ],
        },
        bootstrap=boot,
        cross_validation=cv,
        notes=notes,
    )
    return dataclasses.replace(result, report=report)
