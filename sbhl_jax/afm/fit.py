"""Global fit of the polymer model to many AFM sawtooth curves (`sb.fit_afm`, SPEC 11).

Global parameters θ_g = (b, α0, Δx_f, α_e, Δx_e), fitted in log space within
bounds; per-curve nuisance parameters L_k (the available length of each
segment, i.e. the contour length between ruptures), one per peak. The loss is
the negative log-likelihood of the data:
  Σ_curves [ force-curve loss (Gaussian noise σ_c, ruptures at the observed
  extensions; `losses.force_curve_loss`) + rupture NLL (Bell first passage
  along the curve's own loading history; `losses.rupture_nll`) ],
vmapped over padded curves and minimised by damped Newton steps on the
block-arrow Hessian (`newton.arrow_newton`: exact per-curve (5 + K)² Hessians,
the L_k eliminated by a Schur complement per curve), or by L-BFGS (optax,
`method="lbfgs"`). Uncertainties: the inverse of that Hessian at the optimum,
reduced to the five globals by the same Schur complements.
"""

from __future__ import annotations

import dataclasses
import time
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


@dataclasses.dataclass(frozen=True)
class AFMFitResult:
    """What `fit_afm` returns.

    params: the fitted PolymerParams (formation off); uncertainty: per global
    parameter, the standard deviation of its natural log (≈ relative error) and
    the ± in its own unit; report: numbers for the fit report (see
    `sbhl_jax.afm.report`); available_lengths / rupture_extensions: per fitted
    curve, L_k and x_k (nm); names: the fitted curves; covariance: 5x5 of the log
    global parameters; hessians: per fitted curve, the Hessian of its loss at the
    optimum in (log θ_g, log L_k), [C, 5 + K, 5 + K] (padded peaks: zero rows).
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

    def model_force(self, i: int, extension=None):
        """Model force (pN) of fitted curve i at `extension` (nm; default: its data points)."""
        from .losses import model_force

        b = self.batch
        x = b.extension[i] if extension is None else jnp.asarray(extension, dtype=float)
        la = jnp.asarray(self.available_lengths[i])
        xr = jnp.asarray(self.rupture_extensions[i])
        return np.asarray(model_force(x, la, xr, jnp.ones(la.shape, bool), self.params))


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


def curve_loss(log_g, log_la, batch_c: CurveBatch, kT, nll_weight=1.0):
    """Loss of one curve (the fields of `batch_c` without the leading C axis).

    nll_weight = 0: the force-curve loss alone (stage 1 of the fit: b and L_k);
    a traced weight, not a Python branch, so that every stage shares one compilation.
    """
    params = _params_from_log(log_g, kT)
    la = jnp.where(batch_c.peak_mask, jnp.exp(log_la), 1.0 + 2.0 * batch_c.rupture_extension)
    fl = force_curve_loss(
        params,
        la,
        batch_c.rupture_extension,
        batch_c.peak_mask,
        batch_c.extension,
        batch_c.force,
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
    return fl + nll_weight * nll


def total_loss(log_g, log_la, batch: CurveBatch, kT, nll_weight=1.0):
    """Σ over curves of `curve_loss` (vmapped)."""
    per = jax.vmap(curve_loss, in_axes=(None, 0, 0, None, None))(
        log_g, log_la, batch, kT, nll_weight
    )
    return jnp.sum(per)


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


def _curve_hessians(log_g, log_la, batch, kT, nll_weight=1.0):
    """Per curve, the Hessian of its loss in (log θ_g, log L_k): [C, 5 + K, 5 + K]."""
    n_g = log_g.shape[0]

    def per_curve(log_la_c, batch_c):
        def f(theta):
            return curve_loss(theta[:n_g], theta[n_g:], batch_c, kT, nll_weight)

        return jax.hessian(f)(jnp.concatenate([log_g, log_la_c]))

    return jax.vmap(per_curve)(log_la, batch)


def _curve_derivatives(log_g, log_la, batch, kT, nll_weight=1.0):
    """Per curve: loss [C], gradient [C, 5 + K] and Hessian [C, 5 + K, 5 + K] in (log θ_g, log L_k).

    One forward-over-reverse pass (jacfwd of value_and_grad) gives all three.
    """
    n_g = log_g.shape[0]

    def per_curve(log_la_c, batch_c):
        def f(theta):
            return curve_loss(theta[:n_g], theta[n_g:], batch_c, kT, nll_weight)

        def grad_with_value(theta):
            v, g = jax.value_and_grad(f)(theta)
            return g, (v, g)

        hess, (v, g) = jax.jacfwd(grad_with_value, has_aux=True)(jnp.concatenate([log_g, log_la_c]))
        return v, g, hess

    return jax.vmap(per_curve)(log_la, batch)


@jax.jit
def _newton_stage(
    log_g0, log_la0, lo, hi, lo_l, hi_l, free_g, free_l, batch, kT, nll_weight, max_iter, gtol
):
    """One stage of the fit by `arrow_newton`; every stage shares this one compilation."""
    return arrow_newton(
        lambda g, la: _curve_derivatives(g, la, batch, kT, nll_weight),
        lambda g, la: total_loss(g, la, batch, kT, nll_weight),
        log_g0,
        log_la0,
        lo_g=lo,
        hi_g=hi,
        lo_l=lo_l,
        hi_l=hi_l,
        free_g=free_g,
        free_l=free_l,
        max_iter=max_iter,
        gtol=gtol,
    )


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


def _covariance_from_hessians(h, free_l, n_g=5):
    """Cov of log θ_g from per-curve Hessians h [C, n_g + K, n_g + K].

    The free L_k (free_l [C, K]: valid peaks not held at a bound) are eliminated by a
    Schur complement per curve; the others are held fixed. Returns (cov, information).
    """
    h = np.asarray(h)
    total = np.zeros((n_g, n_g))
    for h_c, free in zip(h, np.asarray(free_l), strict=True):
        h_gg, h_gl, h_ll = h_c[:n_g, :n_g], h_c[:n_g, n_g:][:, free], h_c[n_g:, n_g:][free][:, free]
        total += h_gg - h_gl @ np.linalg.solve(h_ll, h_gl.T) if free.any() else h_gg
    return np.linalg.inv(total), total


def _global_covariance(log_g, log_la, batch, kT, free_l=None):
    """Cov of log θ_g: inverse of the Hessian with the L_k eliminated (Schur complement)."""
    h = _hessians_jit(log_g, log_la, batch, kT, jnp.asarray(1.0))
    free_l = batch.peak_mask if free_l is None else free_l
    return _covariance_from_hessians(h, free_l, log_g.shape[0])


_hessians_jit = jax.jit(_curve_hessians)


def _progress_writer(progress):
    """`progress` of `fit_afm` as a function of one message."""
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
    with x > 0, the samples `fit_per_peak` fits. progress: True (stage messages on stderr)
    or a callable taking each message (preprocessing, each stage's loss, scaled gradient
    norm and time, the report). A fit that did not converge warns, and its uncertainties
    are NaN with `available` False: a Hessian away from the optimum says nothing about them.
    """
    require_x64()
    say = _progress_writer(progress)
    if method not in ("newton", "lbfgs"):
        raise ValueError(f"fit_afm: method must be 'newton' or 'lbfgs', got {method!r}")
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
        say(f"preprocessing {len(curves)} curves (contact point, baseline, peaks)")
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
    lo_l = jnp.asarray(np.log(xr / float(start.z_reg)))
    hi_l = jnp.asarray(np.log(xr / Z_RUPTURE_MIN))
    log_la0 = jnp.clip(jnp.log(jnp.asarray(initial_available_lengths(batch, start))), lo_l, hi_l)

    def check(stage, log_g, log_la):
        if not (np.all(np.isfinite(np.asarray(log_g))) and np.all(np.isfinite(np.asarray(log_la)))):
            raise FloatingPointError(
                f"fit_afm: stage {stage} of the fit ended with non-finite parameters "
                f"(log θ_g = {np.asarray(log_g).tolist()}); check the peaks and the start values"
            )

    # stage 1: b and the L_k from the force curves alone. From a start far off,
    # the initial L_k put ruptures near the pole of Eq. (1), where the Bell
    # factors are astronomical (capped at e^200); the shapes fix that first.
    t_stage = []
    if method == "newton":

        def run(log_g, log_la, nll_weight, free_g):
            st = _newton_stage(
                log_g,
                log_la,
                lo,
                hi,
                lo_l,
                hi_l,
                jnp.asarray(free_g),
                batch.peak_mask,
                batch,
                kT,
                jnp.asarray(nll_weight),
                jnp.asarray(max_iter),
                jnp.asarray(gtol),
            )
            jax.block_until_ready(st)  # dispatch is asynchronous: time the work, not the call
            t_stage.append(time.perf_counter())
            say(
                f"stage {len(t_stage)} ({what[len(t_stage) - 1]}): loss {float(jnp.sum(st.value)):.6g}, "
                f"|scaled gradient| {float(st.grad_norm):.3g} (gtol {gtol}), {int(st.n_iter)} "
                f"iterations, {RESULTS(int(st.result)).message.split(':')[0]} "
                f"({t_stage[-1] - (t_stage[-2] if len(t_stage) > 1 else t_start):.1f} s"
                f"{', with compilation' if len(t_stage) == 1 else ''})"
            )
            return st

        what = ("b and the L_k, force curves only", "all parameters, force curves and ruptures")
        say(
            f"fitting {len(kept)} curves, {int(np.asarray(batch.peak_mask).sum())} peaks: "
            "damped Newton, 2 stages (the first compiles, ~5-10 s)"
        )
        s1 = run(log_g0, log_la0, 0.0, [True, False, False, False, False])
        check(1, s1.theta_g, s1.theta_l)
        # stage 2: everything from there: Newton steps on the exact Hessian need no
        # separate stage for the Bell parameters (L-BFGS did, see below)
        s2 = run(s1.theta_g, s1.theta_l, 1.0, [True] * len(GLOBAL_NAMES))
        check(2, s2.theta_g, s2.theta_l)
        log_g, log_la = s2.theta_g, s2.theta_l
        loss = float(jnp.sum(s2.value))
        n_iter, n_iter1 = int(s2.n_iter), int(s1.n_iter)
        outcome = RESULTS(int(s2.result))
        converged = outcome == RESULTS.successful
        if not converged:
            warnings.warn(
                f"fit_afm: {outcome.message} (|scaled gradient| = {float(s2.grad_norm):.3g}, "
                f"gtol = {gtol})",
                stacklevel=2,
            )
        hess = s2.hess
        optimiser = {
            "method": "newton",
            "hessian_evaluations": int(s1.n_accepted) + int(s2.n_accepted) + 2,
            "result": outcome.message,
            "grad_norm": float(s2.grad_norm),
            "seconds_stage": [t_stage[0] - t_start, t_stage[1] - t_stage[0]],
        }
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

        log_g1, log_la, _, n_iter1 = run(log_g0, log_la0, 0.0, 1.0)
        check(1, log_g1, log_la)
        log_g1 = log_g0.at[0].set(log_g1[0])
        # stage 2: the global parameters with the L_k held (a well-conditioned 5-d
        # problem: all L_k free from a far start, L-BFGS ran its Bell parameters
        # onto the bounds); stage 3: everything, from there (the optimum the
        # Hessian needs).
        log_g2, _, _, n_iter2 = run(log_g1, log_la, 1.0, 0.0)
        check(2, log_g2, log_la)
        log_g, log_la, loss, n_iter = run(log_g2, log_la, 1.0, 1.0)
        check(3, log_g, log_la)
        n_iter1, n_iter, loss = int(n_iter1 + n_iter2), int(n_iter), float(loss)
        converged = n_iter < max_iter
        hess = _hessians_jit(log_g, log_la, batch, kT, jnp.asarray(1.0))
        optimiser = {"method": "lbfgs"}
    t_fit = time.perf_counter() - t_start
    la_at_bound = np.asarray(batch.peak_mask) & (
        (np.asarray(log_la) <= np.asarray(lo_l) + 1e-9)
        | (np.asarray(log_la) >= np.asarray(hi_l) - 1e-9)
    )
    cov, _ = _covariance_from_hessians(
        hess, np.asarray(batch.peak_mask) & ~la_at_bound, len(GLOBAL_NAMES)
    )
    params = _params_from_log(log_g, kT)
    params = jax.tree_util.tree_map(lambda a: float(a) if isinstance(a, jax.Array) else a, params)
    std_log = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    values = np.exp(np.asarray(log_g))
    at_bound = (np.asarray(log_g) <= np.asarray(lo) + 1e-9) | (
        np.asarray(log_g) >= np.asarray(hi) - 1e-9
    )
    if not converged:
        # the Hessian of a point that is not the optimum is no covariance: say so, not ±0
        std_log = np.full_like(std_log, np.nan)
    uncertainty = {
        n: {
            "std_log": float(s),
            "plus_minus": float(v * s),
            "at_bound": bool(b),
            "available": bool(converged),
        }
        for n, s, v, b in zip(GLOBAL_NAMES, std_log, values, at_bound, strict=True)
    }
    la = np.exp(np.asarray(log_la))
    km = np.asarray(batch.peak_mask)
    available_lengths = [la[i, km[i]] for i in range(len(kept))]
    rupture_extensions = [xr[i, km[i]] for i in range(len(kept))]

    from .report import fit_report

    say("report: residuals and rupture-force statistics")
    result = AFMFitResult(
        params=params,
        uncertainty=uncertainty,
        report={},
        available_lengths=available_lengths,
        rupture_extensions=rupture_extensions,
        names=[c.name for c in kept],
        covariance=cov,
        batch=batch,
        hessians=np.asarray(hess),
    )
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
    )
    return dataclasses.replace(result, report=report)
