"""Curve-level uncertainty and the cross-validated predictive check of an AFM fit.

The samples of one AFM curve are not independent (correlated noise, a model
that does not describe every curve exactly): the curves are. So the honest
resampling unit is the curve:

- `bootstrap`: whole curves drawn with replacement, i.e. multinomial weights on
  the curves' losses; each resample is refitted from the full fit's optimum
  (warm start, no stage 1, from the optimum's own derivatives) in the fit's own
  compilation (same shapes, weights are a traced argument). Covariance of log θ_g over the resamples (Efron &
  Tibshirani 1993, ch. 6; resampling clusters: Davison & Hinkley 1997, §3.8).
- the sandwich covariance clustered by curve is computed by `fit_afm` itself
  (`covariance.sandwich_covariance`).
- `cross_validate`: K folds of curves; each fold's curves get weight 0, the
  global parameters (and the spreads of per-curve globals) are refitted on the others,
  then each held-out curve's own L_k (offset, b_c) are fitted to its force curve
  alone (no rupture term: its ruptures are what is predicted), and each of its
  ruptures is scored by the probability integral transform u = 1 - exp(-H) of
  the Bell first passage along its loading history (Dawid 1984, prequential PIT);
  with a rate prefactor heterogeneous across curves, u is averaged over its fitted
  log-normal population (the held-out curve's own value is unknown).
  Under a model that predicts new curves, u ~ Uniform(0, 1): the KS test says
  how far off; u near 0 = the rupture came at a lower force than predicted (the
  model over-predicts that force), near 1 = at a higher one.
"""

from __future__ import annotations

import sys
import time

import jax.numpy as jnp
import numpy as np

from .events import event_statistics
from .newton import RESULTS
from .problem import fitted_spreads, params_from_log
from .solve import run_stage, solve


class _Progress:
    """A text progress bar on stderr (no dependency): `n/total [####    ] elapsed, eta`."""

    def __init__(self, total, label, enabled=True, width=30):
        self.total, self.label, self.enabled, self.width = total, label, enabled, width
        self.t0 = time.perf_counter()

    def update(self, n):
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        eta = el / n * (self.total - n) if n else float("nan")
        fill = int(self.width * n / self.total)
        sys.stderr.write(
            f"\r{self.label} {n}/{self.total} [{'#' * fill}{' ' * (self.width - fill)}] "
            f"{el:.0f} s, eta {eta:.0f} s"
        )
        if n == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def bootstrap(result, n_resamples=200, *, seed=0, progress=False):
    """Bootstrap over whole curves: `n_resamples` refits with multinomial curve weights.

    Each refit starts at the full fit's optimum (warm start) and runs stage 2 (and,
    with per-curve globals, the spreads' EM). Returns {"samples": [R, n_g] log θ_g,
    "spreads": {per-curve global: [R] s} or None, "spread": b's [R] (hierarchical) or None,
    "covariance": n_g x n_g, "n_resamples", "n_not_converged", "seconds"}.
    """
    pr = result.problem
    c = pr.batch.peak_mask.shape[0]
    rng = np.random.default_rng(seed)
    bar = _Progress(n_resamples, "bootstrap", progress)
    t0 = time.perf_counter()
    samples, spreads, bad = [], [], 0
    spread0 = fitted_spreads(pr.layout, result.spreads)
    for r in range(n_resamples):
        w = rng.multinomial(c, np.full(c, 1.0 / c)).astype(float)
        st, spread, *_ = solve(
            pr,
            jnp.asarray(result.theta_g),
            jnp.asarray(result.theta_l),
            w,
            spread0,
            stage1=False,
            derivatives0=result.optimum_derivatives,
        )
        bad += int(st.result) != int(RESULTS.successful)
        samples.append(np.asarray(st.theta_g))
        spreads.append(spread)
        bar.update(r + 1)
    samples = np.asarray(samples)
    per_curve = pr.layout.per_curve
    by_name = {n: np.asarray(spreads)[:, j] for j, n in enumerate(per_curve)} or None
    return {
        "samples": samples,
        "spreads": by_name,
        "spread": by_name.get("persistence_length") if by_name else None,
        "covariance": np.cov(samples, rowvar=False),
        "n_resamples": int(n_resamples),
        "n_not_converged": int(bad),
        "seconds": time.perf_counter() - t0,
    }


def held_out_pit(result, log_g, theta_l, curves, spread=None):
    """PIT of every rupture of `curves` (indices) under log θ_g and their θ_l (numpy).

    b_c is each curve's own (fitted to its force curve); a rate prefactor fitted per curve
    (`Layout.heterogeneity`) is not known for a new curve, so its PIT integrates over the
    fitted population, log α_c ~ N(log α, s²) (`spread`: s of each of `Layout.per_curve`;
    None: the fit's). Returns (PIT, observed force, is end bond, predicted median force) of
    those ruptures.
    """
    pr = result.problem
    k = pr.batch.peak_mask.shape[1]
    params = params_from_log(jnp.asarray(log_g), pr.model)
    layout = pr.layout
    spread = fitted_spreads(layout, result.spreads) if spread is None else spread
    spread = np.broadcast_to(np.asarray(spread, dtype=float).ravel(), (len(layout.per_curve),))
    if layout.hierarchical:
        b_c = np.exp(np.asarray(theta_l)[:, layout.column("persistence_length", k)])
    else:
        b_c = np.full(theta_l.shape[0], float(np.exp(log_g[0])))
    values = {"persistence_length": b_c}
    mixture = {n: float(spread[layout.per_curve.index(n)]) for n in layout.heterogeneity}
    ev = event_statistics(
        params, values, np.exp(np.asarray(theta_l)[:, :k]), pr.batch, mixture=mixture
    )
    sel = np.zeros(theta_l.shape[0], bool)
    sel[np.asarray(curves, dtype=int)] = True
    m = ev["mask"] & sel[:, None]
    return ev["pit"][m], ev["force"][m], ev["is_end"][m], ev["predicted_median"][m]


def pit_misfit(pit, *, predicted_median, n_bins=3):
    """Where a PIT sample departs from uniform: by tercile of the predicted median rupture
    force, the mean PIT (0.5 if calibrated) and the fractions below 0.1 and above 0.9 (0.1
    each if calibrated). Grouped by what the model predicts, not by the observed force: by
    observed force even a calibrated model reads low in the weakest third (a weak rupture
    has a low PIT because it is weak)."""
    ok = np.isfinite(predicted_median)
    pit, predicted_median = pit[ok], predicted_median[ok]
    if not pit.size:  # no event with a predicted median on its grid: no rows
        return []
    edges = np.quantile(predicted_median, np.linspace(0.0, 1.0, n_bins + 1))
    rows = []
    for j in range(n_bins):
        sel = (predicted_median >= edges[j]) & (
            predicted_median <= edges[j + 1] if j == n_bins - 1 else predicted_median < edges[j + 1]
        )
        u = pit[sel]
        mean = float(np.mean(u)) if u.size else float("nan")
        rows.append(
            {
                "predicted_median_pN": [float(edges[j]), float(edges[j + 1])],
                "n": int(u.size),
                "mean_pit": mean,
                "below_0.1": float(np.mean(u < 0.1)) if u.size else float("nan"),
                "above_0.9": float(np.mean(u > 0.9)) if u.size else float("nan"),
                "reading": (
                    "over-predicted (ruptures come at lower force than the model says)"
                    if mean < 0.4
                    else "under-predicted (ruptures come at higher force than the model says)"
                    if mean > 0.6
                    else "about right"
                ),
            }
        )
    return rows


def cross_validate(result, folds=5, *, seed=0):
    """K-fold cross-validated PIT of held-out ruptures (see the module docstring).

    Returns {"folds", "pit", "observed_force", "predicted_median", "is_end",
    "fold_of_curve", "ks": (D, p), "misfit": `pit_misfit` rows, "pit_histogram": the
    fractions of the PIT in ten bins of 0.1 (0.1 each if calibrated; a hump: the model's
    spread too wide, a U: too narrow), "seconds"}.
    """
    from scipy import stats  # optional heavy dependency: imported where it is needed

    pr = result.problem
    c = pr.batch.peak_mask.shape[0]
    if not 2 <= folds <= c:
        raise ValueError(f"cross_validate: folds must be in [2, {c}] (the curves), got {folds!r}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    fold_of = np.empty(c, int)
    fold_of[rng.permutation(c)] = np.arange(c) % folds
    spread0 = fitted_spreads(pr.layout, result.spreads)
    pit, force, is_end, median, bad = [], [], [], [], 0
    for f in range(folds):
        held = fold_of == f
        w_train = (~held).astype(float)
        st, spread, *_ = solve(
            pr,
            jnp.asarray(result.theta_g),
            jnp.asarray(result.theta_l),
            w_train,
            spread0,
            stage1=False,
            derivatives0=result.optimum_derivatives,
        )
        bad += int(st.result) != int(RESULTS.successful)
        # the held-out curves' own θ_l from their force curves alone, from the data-only start
        theta_l = np.where(held[:, None], np.asarray(pr.theta_l0), np.asarray(st.theta_l))
        for name in pr.layout.per_curve:  # held-out curves start at the median
            iu = pr.layout.column(name, pr.batch.peak_mask.shape[1])
            theta_l[held, iu] = float(st.theta_g[pr.names.index(name)])
        st_h = run_stage(
            pr,
            st.theta_g,
            jnp.asarray(theta_l),
            held.astype(float),
            0.0,
            [False] * len(pr.names),
            spread,
        )
        u, fo, e, med = held_out_pit(
            result, np.asarray(st.theta_g), np.asarray(st_h.theta_l), np.nonzero(held)[0], spread
        )
        pit.append(u)
        force.append(fo)
        is_end.append(e)
        median.append(med)
    pit, force, is_end = np.concatenate(pit), np.concatenate(force), np.concatenate(is_end)
    median = np.concatenate(median)
    ks = stats.kstest(pit, "uniform")
    return {
        "folds": int(folds),
        "pit": pit,
        "observed_force": force,
        "predicted_median": median,
        "is_end": is_end,
        "fold_of_curve": fold_of,
        "ks": (float(ks.statistic), float(ks.pvalue)),
        "misfit": pit_misfit(pit, predicted_median=median),
        # the events whose predicted CDF stays below 1/2 on its grid: in the KS test, not in
        # the misfit rows
        "n_without_median": int(np.sum(~np.isfinite(median))),
        "pit_histogram": (np.histogram(pit, bins=10, range=(0.0, 1.0))[0] / pit.size).tolist(),
        "n_not_converged": int(bad),
        "seconds": time.perf_counter() - t0,
    }
