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
  of log b_c) ].

`fit_afm` is a pipeline of named stages over the modules that hold the work:
the options and the curves are checked, raw curves prepared (`preprocess`), the
curves packed and the bounds set (`problem`), the loss minimised by damped
Newton steps or L-BFGS (`solve`), the covariances of the log globals computed
(`covariance`: Hessian, and sandwich clustered by curve, the default), the
bootstrap and the cross-validation run (`uncertainty`), and the report written
(`report`).
"""

from __future__ import annotations

import dataclasses
import sys
import time
import typing
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validation import require_x64
from ..params import PolymerParams
from .covariance import covariance_from_hessians, sandwich_covariance, uncertainty_table
from .curves import AFMCurve, check_curve_list
from .losses import model_force
from .newton import RESULTS
from .preprocess import PreparedCurve, branch_points, prepare_curve
from .problem import (
    DEFAULT_BOUNDS,
    HETEROGENEOUS,
    VARIANTS,
    CurveBatch,
    Problem,
    check_peaks,
    make_problem,
    pack_curves,
    params_from_log,
)
from .report import fit_report
from .solve import free_locals, solve, solve_lbfgs
from .uncertainty import bootstrap, cross_validate

#: The covariance methods of `fit_afm(uncertainty=...)`.
UNCERTAINTY_METHODS = ("sandwich", "hessian", "bootstrap")

#: The variant `fit_afm` and `sbhl fit` fit unless told: b per curve about a fitted
#: log-normal population, and a force offset per curve. The real curves prefer it: it has
#: the lowest AIC and BIC of the four on CNGA1 and on the JPK curves (docs/fitting.md,
#: the variant table), and on two disjoint halves of CNGA1 its estimates agree within
#: 0.6 combined standard deviations for every global parameter (tests/test_afm_real.py).
DEFAULT_VARIANT = "hierarchical+offset"


@dataclasses.dataclass(frozen=True)
class AFMFitResult:
    """What `fit_afm` returns.

    Attributes:
        params: The fitted PolymerParams (formation off; for a hierarchical variant
            b is the population median exp(μ)).
        uncertainty: Per global parameter, the standard deviation of its natural log
            (≈ relative error) and the ± in its own unit, by the default method
            (`uncertainty_method`).
        report: Numbers for the fit report (see `sbhl_jax.afm.report`).
        available_lengths: Per fitted curve, the L_k (nm).
        rupture_extensions: Per fitted curve, the x_k (nm).
        names: The fitted curves.
        covariance: 5x5, the Hessian covariance of the log global parameters (the
            inverse information).
        batch: The fitted curves padded to common shapes (`CurveBatch`).
        hessians: Per fitted curve, the Hessian of its loss at the optimum in
            (log θ_g, θ_l).
        variant: The model variant (`VARIANTS`).
        persistence_lengths: Per fitted curve, b_c (nm), hierarchical variants; else None.
        offsets: Per fitted curve, f_c (pN), variants with an offset; else None.
        spread: s of log b_c (hierarchical variants; else None).
        spreads: Per global with a value per curve (b_c, and `heterogeneity`), the
            fitted s of its log (log units); None where there is none.
        curve_values: Per global with a value per curve, its values [C] (b_c in nm, the
            rates in 1/s); None where there is none.
        covariances: 5x5 of the log global parameters by each method ("hessian",
            "sandwich", "bootstrap" when run).
        uncertainty_method: The method behind `uncertainty` ("hessian" where the one
            asked for is not available).
        theta_g: [5] the optimum's log global parameters.
        theta_l: [C, ...] the optimum's per-curve parameters (log L_k, then f_c
            and/or log b_c by variant).
        problem: What a refit of the same curves needs (bootstrap, cross-validation).
        optimum_derivatives: (loss [C], gradient, Hessian) of each curve's loss at the
            optimum, in (log θ_g, θ_l), where the optimiser computed them all (Newton;
            None for L-BFGS): the refits start from them instead of evaluating them again.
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
    variant: str = DEFAULT_VARIANT
    persistence_lengths: np.ndarray | None = None
    offsets: np.ndarray | None = None
    spread: float | None = None
    spreads: dict | None = None
    curve_values: dict | None = None
    covariances: dict = dataclasses.field(default_factory=dict, repr=False)
    uncertainty_method: str = "hessian"
    theta_g: np.ndarray | None = dataclasses.field(default=None, repr=False)
    theta_l: np.ndarray | None = dataclasses.field(default=None, repr=False)
    problem: Problem | None = dataclasses.field(default=None, repr=False)
    optimum_derivatives: tuple | None = dataclasses.field(default=None, repr=False)

    def curve_params(self, i: int) -> PolymerParams:
        """The PolymerParams of fitted curve i (its own b_c, α0_c, ... where the fit has one
        per curve).

        Args:
            i: Index of the fitted curve.

        Returns:
            `params`, with the curve's own value of every global fitted per curve.
        """
        p = self.params
        for name, values in (self.curve_values or {}).items():
            p = eqx.tree_at(lambda q, n=name: getattr(q, n), p, float(values[i]))
        return p

    def model_force(self, i: int, extension=None):
        """Model force (pN) of fitted curve i at `extension` (nm; default: its data points),
        its baseline offset included.

        Args:
            i: Index of the fitted curve.
            extension: Extensions (nm); None: the curve's data points.

        Returns:
            A numpy array of forces (pN), of the shape of the extensions.
        """
        b = self.batch
        x = b.extension[i] if extension is None else jnp.asarray(extension, dtype=float)
        la = jnp.asarray(self.available_lengths[i])
        xr = jnp.asarray(self.rupture_extensions[i])
        f = _model_force(x, la, xr, jnp.ones(la.shape, bool), self.curve_params(i))
        off = 0.0 if self.offsets is None else float(self.offsets[i])
        return np.asarray(f) + off


_model_force = jax.jit(model_force)  # one program, not one per operation


def _progress_writer(progress):
    """`progress` of `fit_afm` as a function of one message (True: lines on stderr)."""
    if callable(progress):
        return progress
    if progress:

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
    variant: str = DEFAULT_VARIANT,
    heterogeneity=(),
    end_bond: str = "after_loops",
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
    log-normal about the fitted median b with fitted spread s), "hierarchical+offset" (the
    default, `DEFAULT_VARIANT`: the variant real curves prefer). heterogeneity: rate
    prefactors that vary from curve to curve (`problem.HETEROGENEOUS`: "alpha0",
    "alpha_end"), each log-normal about its fitted median with a fitted spread, like b_c
    (barrier heterogeneity); the cross-validation integrates held-out curves over it.
    end_bond: what the detachment's likelihood is conditioned on: "after_loops" (the
    default; the curves show every loop before detachment, so the end bond's survival
    is counted from the last loop on: the detachment given its history) or "whole_curve"
    (its survival over the whole curve: the joint density of the ruptures and of their
    order, biased on such curves; kept for comparison). See `losses.rupture_nll`.
    uncertainty: the method behind `.uncertainty` and the report's ±: "sandwich" (robust,
    clustered by curve; the default; with 5 curves or fewer it cannot be formed and the
    Hessian's is reported with a warning: it counts every sample as independent),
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

    Args:
        curves: `AFMCurve`s (with `peaks`), or raw curves or `PreparedCurve`s
            (peaks=None).
        peaks: Per curve, the rupture extensions (nm, increasing; the last the
            detachment); None: from preprocessing.
        start: Initial parameters; None: the paper's (formation off). Its rate law is
            the fit's: kinetics="dhs" adds the barriers (`problem.DHS_NAMES`) to the
            fitted globals and holds its ν (ν = 1, Bell's law, is refused).
        speed: Pulling speed (nm/s) where a curve does not say; > 0.
        noise: σ of the force noise (pN), > 0; None: estimated per curve.
        bounds: Bounds of global parameters, merged into the defaults
            (`DEFAULT_BOUNDS`).
        fit_from: nm; points at smaller extension are left out.
        tail: nm past the last rupture kept in the loss.
        spring_in_series: Include each curve's cantilever in the loading rate.
        max_iter: Trial steps (Newton) or iterations (L-BFGS) per stage.
        gtol: Stop at a scaled gradient below this.
        method: "newton" or "lbfgs" (with variant="shared" only).
        points: "curve" or "branches" (prepared curves only).
        variant: "shared", "offset", "hierarchical" or "hierarchical+offset" (default).
        heterogeneity: Names of rate prefactors fitted per curve, () (none; default),
            ("alpha0",), ("alpha_end",) or both.
        end_bond: "after_loops" (default) or "whole_curve".
        uncertainty: "sandwich", "hessian" or "bootstrap".
        n_bootstrap: Bootstrap resamples (>= 2 with "bootstrap").
        cv_folds: 0 (off) or K >= 2 folds of the cross-validation.
        seed: Random numbers of the folds and the bootstrap.
        progress: False, True (messages on stderr) or a callable taking each message.

    Returns:
        The `AFMFitResult`, its report included.

    Raises:
        RuntimeError: float64 is not enabled.
        ValueError: an option is out of its choices (`method`, `variant`, "lbfgs" with
            a variant other than "shared", `uncertainty`, `n_bootstrap`, `cv_folds`,
            `end_bond`, `points`, "branches" with `peaks`), no curves, peak lists not one per
            curve, invalid peaks, `speed` or `noise` not > 0, bounds for unknown
            parameters, or a start of kinetics="dhs" with ν = 1.
        TypeError: a curve is not an `AFMCurve` or `PreparedCurve`.
    """
    require_x64()
    say = _progress_writer(progress)
    _check_options(method, variant, uncertainty, n_bootstrap, cv_folds, end_bond)
    layout = VARIANTS[variant]._replace(
        heterogeneity=_check_heterogeneity(heterogeneity, method),
        end_after_loops=end_bond == "after_loops",
    )
    t_start = time.perf_counter()
    inputs = _prepare_inputs(curves, peaks, points, say)
    bounds, start = _check_values(speed, noise, bounds, start)
    sel = _select_curves(*inputs, noise)
    problem, log_g0 = _set_up(
        sel, layout, start, bounds, noise, speed, fit_from, tail, spring_in_series, max_iter, gtol
    )
    opt = _optimise(problem, log_g0, method, variant, t_start, say)
    t_fit = time.perf_counter() - t_start
    covariances, free_loc, notes = _covariances(problem, opt, say)
    if opt.optimiser.get("em_converged") is False:
        notes.append(_EM_NOTE)
        warnings.warn(f"fit_afm: {_EM_NOTE}", stacklevel=2)
    result = _result(problem, opt, sel.curves, variant, covariances)
    result, boot, cv = _uncertainty_stages(
        result, opt.converged, uncertainty, n_bootstrap, cv_folds, seed, progress, notes, say
    )
    say("report: residuals and rupture-force statistics")
    report = fit_report(
        result,
        n_iter=opt.n_iter,
        n_iter_stage1=opt.n_iter1,
        loss=opt.loss,
        seconds=time.perf_counter() - t_start,
        seconds_fit=t_fit,
        skipped=sel.skipped,
        start=start,
        max_iter=max_iter,
        converged=bool(opt.converged),
        optimiser=_optimiser_numbers(problem, opt, free_loc, points, result.names),
        bootstrap=boot,
        cross_validation=cv,
        notes=notes,
    )
    return dataclasses.replace(result, report=report)


#: What a fit whose spreads' Laplace-EM stopped short of its tolerance says.
_EM_NOTE = (
    "the spreads' EM stopped before |Δ log s| < 1e-3 (at its 40-update limit, or at a "
    "point whose per-curve Hessians are not positive definite): the spreads and the "
    "per-curve values may not be at their optimum"
)


class _Selected(typing.NamedTuple):
    """The curves with peaks, their peaks, per-curve noise and loss samples, the skipped."""

    curves: list
    peaks: list
    noise: list  # per kept curve, σ (pN) of the preprocessing (empty: none, or noise= given)
    points: list | None  # per kept curve, the samples of the force-curve loss (bool [T])
    skipped: list  # names of the curves with no peaks


class _Optimum(typing.NamedTuple):
    """What the optimiser hands on: the optimum, its derivatives, the optimiser's numbers."""

    log_g: jax.Array  # [5] log θ_g
    theta_l: jax.Array  # [C, K + n_extra]
    hess: jax.Array  # [C, 5 + K', 5 + K'] per-curve Hessians
    grad: jax.Array  # [C, 5 + K'] per-curve gradients
    loss: float
    n_iter: int  # iterations after stage 1 (L-BFGS: of its last stage)
    n_iter1: int  # iterations of stage 1 (L-BFGS: of stages 1 and 2)
    converged: bool
    spread: np.ndarray | None  # s of each of `Layout.per_curve` (None: none)
    optimiser: dict  # the optimiser's own numbers, for the report
    value: jax.Array | None = None  # [C] per-curve losses (Newton; None: L-BFGS)


#: The choices of `fit_afm(end_bond=...)`.
END_BOND_CHOICES = ("after_loops", "whole_curve")


def _check_options(method, variant, uncertainty, n_bootstrap, cv_folds, end_bond="after_loops"):
    """ValueError for an option of `fit_afm` out of its choices."""
    if method not in ("newton", "lbfgs"):
        raise ValueError(f"fit_afm: method must be 'newton' or 'lbfgs', got {method!r}")
    if variant not in VARIANTS:
        raise ValueError(f"fit_afm: variant must be one of {sorted(VARIANTS)}, got {variant!r}")
    if method == "lbfgs" and variant != "shared":
        raise ValueError(
            f"fit_afm: method='lbfgs' fits only variant='shared', got variant={variant!r} "
            "(pass variant='shared')"
        )
    if uncertainty not in UNCERTAINTY_METHODS:
        raise ValueError(
            f"fit_afm: uncertainty must be one of {UNCERTAINTY_METHODS}, got {uncertainty!r}"
        )
    if uncertainty == "bootstrap" and not n_bootstrap >= 2:
        raise ValueError(f"fit_afm: n_bootstrap must be >= 2, got {n_bootstrap!r}")
    if cv_folds == 1 or cv_folds < 0:
        raise ValueError(f"fit_afm: cv_folds must be 0 (off) or >= 2, got {cv_folds!r}")
    if end_bond not in END_BOND_CHOICES:
        raise ValueError(f"fit_afm: end_bond must be one of {END_BOND_CHOICES}, got {end_bond!r}")


def _check_heterogeneity(heterogeneity, method) -> tuple:
    """The globals `fit_afm(heterogeneity=...)` fits per curve, checked: a tuple of names
    of `HETEROGENEOUS`, each once, with method "newton"."""
    if heterogeneity is None:
        heterogeneity = ()
    names = (heterogeneity,) if isinstance(heterogeneity, str) else tuple(heterogeneity)
    for name in names:
        if name not in HETEROGENEOUS:
            raise ValueError(
                f"fit_afm: heterogeneity names rate prefactors fitted per curve, one of "
                f"{HETEROGENEOUS}; got {name!r}"
            )
    if len(set(names)) != len(names):
        raise ValueError(f"fit_afm: heterogeneity names a parameter twice: {names!r}")
    if names and method != "newton":
        raise ValueError(f"fit_afm: heterogeneity={names!r} needs method='newton'")
    return tuple(n for n in HETEROGENEOUS if n in names)  # θ_l order: HETEROGENEOUS's


def _prepare_inputs(curves, peaks, points, say):
    """(AFMCurves, peaks, per-curve noise or None, per-curve loss samples or None).

    With peaks=None the curves are prepared (`preprocess.prepare_curve`) where they
    are not `PreparedCurve`s already, and the peaks, noise σ and (points="branches")
    the samples of the rising branches are theirs.
    """
    curves = check_curve_list("fit_afm", curves, (AFMCurve, PreparedCurve))
    if not curves:
        raise ValueError("fit_afm: no curves given")
    if points not in ("curve", "branches"):
        raise ValueError(f"fit_afm: points must be 'curve' or 'branches', got {points!r}")
    if points == "branches" and peaks is not None:
        raise ValueError("fit_afm: points='branches' needs peaks=None (prepared curves)")
    curve_noise = None
    curve_points = None
    if peaks is None:
        raw = sum(not isinstance(c, PreparedCurve) for c in curves)
        if raw:  # curves prepared already (`prepare_curves`, `sbhl fit`) need no message
            say(f"preprocessing {raw} curves (contact point, baseline, peaks)")
        prepared = [c if isinstance(c, PreparedCurve) else prepare_curve(c) for c in curves]
        curves = [pc.curve for pc in prepared]
        # the raw maximum of each rising branch: the last sample before the drop
        peaks = [pc.curve.extension[pc.peaks.branch_end] for pc in prepared]
        curve_noise = [pc.noise for pc in prepared]
        if points == "branches":
            curve_points = [branch_points(pc) for pc in prepared]
    if peaks is not None and any(isinstance(c, PreparedCurve) for c in curves):
        raise TypeError("fit_afm: with peaks given, curves must be AFMCurves, not PreparedCurves")
    if len(peaks) != len(curves):
        raise ValueError(f"fit_afm: {len(peaks)} peak lists for {len(curves)} curves")
    return curves, peaks, curve_noise, curve_points


def _check_values(speed, noise, bounds, start):
    """ValueError for a speed, noise or bound out of range. Returns (the bounds merged with
    the defaults, the start parameters: the paper's where None)."""
    if not speed > 0:
        raise ValueError(f"fit_afm: speed must be > 0 nm/s, got {speed!r}")
    if noise is not None and not noise > 0:
        raise ValueError(f"fit_afm: noise must be > 0 pN or None, got {noise!r}")
    unknown = set(bounds or {}) - set(DEFAULT_BOUNDS)
    if unknown:
        raise ValueError(f"fit_afm: bounds for unknown parameters {sorted(unknown)}")
    bounds = {**DEFAULT_BOUNDS, **(bounds or {})}
    if start is not None and start.kinetics == "dhs" and float(start.nu) == 1.0:
        # at ν = 1 the DHS rate is Bell's at every force: the barriers would have no
        # effect on the likelihood, a singular Hessian
        raise ValueError(
            "fit_afm: start has kinetics='dhs' with nu = 1, which is Bell's law at every "
            "force (the barriers do not enter); fit kinetics='bell', or pick nu = 1/2 (cusp) "
            "or 2/3 (linear-cubic)"
        )
    return bounds, PolymerParams(formation=False) if start is None else start


def _select_curves(curves, peaks, curve_noise, curve_points, noise) -> _Selected:
    """The curves with peaks (checked); a curve with none is skipped with a warning."""
    kept, kept_peaks, kept_noise, kept_points, skipped = [], [], [], [], []
    for i, (c, p) in enumerate(zip(curves, peaks, strict=True)):
        p = check_peaks(c, p, i)
        if p.size == 0:
            # stacklevel 3: the caller of fit_afm
            warnings.warn(f"fit_afm: curve {c.name!r} has no peaks; skipped", stacklevel=3)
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
    points = kept_points if curve_points is not None else None
    return _Selected(kept, kept_peaks, kept_noise, points, skipped)


def _set_up(
    sel: _Selected, layout, start, bounds, noise, speed, fit_from, tail, spring_in_series,
    max_iter, gtol,
):  # fmt: skip
    """The selected curves packed (`problem.pack_curves`) and their `Problem`
    (`problem.make_problem`): (problem, log θ_g of the start)."""
    batch = pack_curves(
        sel.curves,
        sel.peaks,
        speed=speed,
        noise=sel.noise if sel.noise else noise,
        fit_from=fit_from,
        tail=tail,
        spring_in_series=spring_in_series,
        point_masks=sel.points,
    )
    return make_problem(batch, layout, start, bounds, max_iter=max_iter, gtol=gtol)


def _optimise(problem: Problem, log_g0, method, variant, t_start, say) -> _Optimum:
    """The optimiser stage: `method` "newton" or "lbfgs" from log θ_g = log_g0."""
    if method == "newton":
        return _optimise_newton(problem, log_g0, variant, t_start, say)
    return _optimise_lbfgs(problem, log_g0, say)


def _optimise_newton(problem: Problem, log_g0, variant, t_start, say) -> _Optimum:
    """Damped Newton (`solve.solve`): stage 1, b and the θ_l from the force curves alone
    (from a start far off, the initial L_k put ruptures near the pole of Eq. (1), where
    the Bell factors are astronomical, capped at e^200: the shapes fix that first);
    stage 2, everything from there (Newton steps on the exact Hessian need no separate
    stage for the Bell parameters); hierarchical variants then the spread's EM."""
    batch, layout = problem.batch, problem.layout
    say(
        f"fitting {batch.peak_mask.shape[0]} curves, {int(np.asarray(batch.peak_mask).sum())} "
        f"peaks, variant {variant}: damped Newton, 2 stages"
        f"{' then the spreads by Laplace-EM' if layout.per_curve else ''} "
        "(the first compiles, ~5-10 s)"
    )
    st, spread, n_iter1, n_iter, t1, n_em, em_ok = solve(problem, log_g0, problem.theta_l0, say=say)
    outcome = RESULTS(int(st.result))
    converged = outcome == RESULTS.successful
    if not converged:
        warnings.warn(
            f"fit_afm: {outcome.message} (|scaled gradient| = {float(st.grad_norm):.3g}, "
            f"gtol = {problem.gtol})",
            stacklevel=4,  # the caller of fit_afm
        )
    optimiser = {
        "method": "newton",
        "result": outcome.message,
        "grad_norm": float(st.grad_norm),
        "seconds_stage": [t1, time.perf_counter() - t_start - t1],
        "em_updates": n_em,
        "em_converged": em_ok,
    }
    return _Optimum(
        log_g=st.theta_g,
        theta_l=st.theta_l,
        hess=st.hess,
        grad=st.grad,
        loss=float(jnp.sum(st.value)),
        n_iter=n_iter,
        n_iter1=n_iter1,
        converged=converged,
        spread=spread if layout.per_curve else None,
        optimiser=optimiser,
        value=st.value,
    )


def _optimise_lbfgs(problem: Problem, log_g0, say) -> _Optimum:
    """L-BFGS in three stages (`solve.solve_lbfgs`); converged: below max_iter iterations."""
    batch = problem.batch
    say(
        f"fitting {batch.peak_mask.shape[0]} curves, {int(np.asarray(batch.peak_mask).sum())} "
        "peaks: L-BFGS, 3 stages (the first compiles)"
    )
    log_g, log_la, loss, n_iter1, n_iter, hess, grad = solve_lbfgs(problem, log_g0, say)
    return _Optimum(
        log_g=log_g,
        theta_l=log_la,
        hess=hess,
        grad=grad,
        loss=loss,
        n_iter=n_iter,
        n_iter1=n_iter1,
        converged=n_iter < problem.max_iter,
        spread=None,
        optimiser={"method": "lbfgs"},
    )


def _covariances(problem: Problem, opt: _Optimum, say):
    """({method: covariance of log θ_g}, the free θ_l at the optimum, notes).

    Hessian, and with more curves than globals the sandwich ones (jackknife, CR1,
    CR2); NaN by every method where the fit did not converge.
    """
    n_c = problem.batch.peak_mask.shape[0]
    free_loc = free_locals(problem, np.asarray(opt.theta_l))
    n_g = len(problem.names)
    notes = []
    if n_c <= n_g:
        notes.append(
            f"sandwich covariance not available: {n_c} curves for {n_g} global "
            "parameters (its curve-clustered meat has rank <= C - 1)"
        )
    methods = ["hessian"] + (["sandwich", "sandwich_cr1", "sandwich_cr2"] if n_c > n_g else [])
    if opt.converged:
        say(f"covariances of the log parameters: {', '.join(methods)}")
        cov_h, _ = covariance_from_hessians(opt.hess, free_loc, n_g)
        covariances = {"hessian": cov_h}
        if n_c > n_g:
            covariances["sandwich"] = sandwich_covariance(opt.hess, opt.grad, free_loc, n_g)
            for corr in ("cr1", "cr2"):
                covariances[f"sandwich_{corr}"] = sandwich_covariance(
                    opt.hess, opt.grad, free_loc, n_g, correction=corr
                )
    else:
        # a Hessian (or a sandwich, or refits) about a point that is not the optimum is no
        # covariance: every method is unavailable, NaN, not a misleading ±
        say("no covariances: the fit did not converge (uncertainties unavailable)")
        cov_h = np.full((n_g, n_g), np.nan)
        covariances = {m: cov_h.copy() for m in methods}
        notes.append("not converged: uncertainties by every method unavailable")
    return covariances, free_loc, notes


def _result(problem: Problem, opt: _Optimum, curves, variant, covariances) -> AFMFitResult:
    """The AFMFitResult of the optimum (its uncertainty and report still empty)."""
    batch, layout = problem.batch, problem.layout
    theta_np = np.asarray(opt.theta_l)
    n_k = batch.peak_mask.shape[1]
    params = params_from_log(opt.log_g, problem.model)
    params = jax.tree_util.tree_map(lambda a: float(a) if isinstance(a, jax.Array) else a, params)
    km = np.asarray(batch.peak_mask)
    xr = np.asarray(batch.rupture_extension)
    la = np.exp(theta_np[:, :n_k])
    per_curve = layout.per_curve
    values = {n: np.exp(theta_np[:, layout.column(n, n_k)]) for n in per_curve}
    spreads = {n: float(opt.spread[j]) for j, n in enumerate(per_curve)}
    return AFMFitResult(
        params=params,
        uncertainty={},
        report={},
        available_lengths=[la[i, km[i]] for i in range(len(curves))],
        rupture_extensions=[xr[i, km[i]] for i in range(len(curves))],
        names=[c.name for c in curves],
        covariance=covariances["hessian"],
        batch=batch,
        hessians=np.asarray(opt.hess),
        variant=variant,
        persistence_lengths=values.get("persistence_length"),
        offsets=theta_np[:, n_k] if layout.offset else None,
        spread=spreads.get("persistence_length"),
        spreads=spreads or None,
        curve_values=values or None,
        covariances=covariances,
        theta_g=np.asarray(opt.log_g),
        theta_l=theta_np,
        problem=problem,
        optimum_derivatives=None if opt.value is None else (opt.value, opt.grad, opt.hess),
    )


def _uncertainty_stages(
    result: AFMFitResult, converged, uncertainty, n_bootstrap, cv_folds, seed, progress, notes, say
):
    """The bootstrap (uncertainty="bootstrap"), the uncertainty table by `uncertainty`, the
    cross-validation (cv_folds > 1). Returns (result, bootstrap numbers, cross-validation
    numbers), None for a stage not run."""
    boot = None
    if uncertainty == "bootstrap":
        boot = _bootstrap_stage(result, converged, n_bootstrap, seed, progress, notes, say)
    result = _with_uncertainty(result, uncertainty, converged, notes)
    return result, boot, _cross_validation_stage(result, converged, cv_folds, seed, notes, say)


def _bootstrap_stage(result: AFMFitResult, converged, n_bootstrap, seed, progress, notes, say):
    """The bootstrap (`uncertainty.bootstrap`), its covariance into `result.covariances`;
    skipped (NaN) where the fit did not converge. Returns its numbers, or None."""
    if not converged:
        n_g = len(result.problem.names)
        result.covariances["bootstrap"] = np.full((n_g, n_g), np.nan)
        notes.append("bootstrap skipped: its refits would start from a fit that did not converge")
        say("bootstrap skipped: the fit did not converge")
        return None
    say(
        f"bootstrap: {n_bootstrap} resamples of whole curves, each refit from the optimum "
        "(stage 2 only)"
    )
    boot = bootstrap(result, n_bootstrap, seed=seed, progress=progress)
    result.covariances["bootstrap"] = boot["covariance"]
    say(
        f"bootstrap: {boot['n_resamples']} resamples, {boot['n_not_converged']} not "
        f"converged ({boot['seconds']:.1f} s)"
    )
    return boot


def _with_uncertainty(result: AFMFitResult, uncertainty, converged, notes) -> AFMFitResult:
    """`result` with its uncertainty table by `uncertainty` (the Hessian's where that
    method is not available)."""
    method_used = uncertainty
    if uncertainty not in result.covariances:
        method_used = "hessian"
        notes.append(f"uncertainty: {uncertainty!r} not available, the Hessian's is reported")
        if converged:
            warnings.warn(
                _hessian_fallback_warning(
                    len(result.names), len(result.problem.names), uncertainty
                ),
                stacklevel=4,
            )
    log_g, pr = result.theta_g, result.problem
    at_bound = (log_g <= np.asarray(pr.lo) + 1e-9) | (log_g >= np.asarray(pr.hi) - 1e-9)
    return dataclasses.replace(
        result,
        uncertainty=uncertainty_table(
            result.covariances[method_used],
            log_g,
            at_bound,
            available=bool(converged),
            names=pr.names,
        ),
        uncertainty_method=method_used,
    )


def _hessian_fallback_warning(n_curves: int, n_globals: int, uncertainty: str) -> str:
    """What `fit_afm` warns where its ± is the Hessian's in place of `uncertainty`."""
    return (
        f"fit_afm: the {uncertainty} covariance needs more curves than the "
        f"{n_globals} global parameters ({n_curves} fitted): the ± reported is the "
        "Hessian's, which counts every sample as independent; on curves with correlated "
        "noise it is several times too small (synthetic AR(1) sets: it covered b in under a "
        f"third of the fits). Fit {n_globals + 1} curves or more for a "
        "curve-clustered ±"
    )


def _cross_validation_stage(result: AFMFitResult, converged, cv_folds, seed, notes, say):
    """The K-fold cross-validation (`uncertainty.cross_validate`) where cv_folds > 1; skipped
    where the fit did not converge. Returns its numbers, or None."""
    if not cv_folds:
        return None
    if not converged:
        notes.append(
            "cross-validation skipped: its refits would start from a fit that did not converge"
        )
        say("cross-validation skipped: the fit did not converge")
        return None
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
    return cv


def _optimiser_numbers(problem: Problem, opt: _Optimum, free_loc, points, names):
    """The optimiser's numbers for the report, with the L_k and the per-curve globals (b_c,
    α0_c, ...) held at a bound."""
    n_k = problem.batch.peak_mask.shape[1]
    la_at_bound = np.asarray(problem.batch.peak_mask) & ~free_loc[:, :n_k]
    layout = problem.layout
    per_curve_at_bound = [
        [names[i], name]
        for name in layout.per_curve
        for i in np.nonzero(~free_loc[:, layout.column(name, n_k)])[0]
    ]
    return {
        **opt.optimiser,
        "points": points,
        "n_available_lengths_at_bound": int(la_at_bound.sum()),
        "available_lengths_at_bound": [
            [names[i], int(k)] for i, k in zip(*np.nonzero(la_at_bound), strict=True)
        ],
        **({"per_curve_at_bound": per_curve_at_bound} if layout.per_curve else {}),
    }
