"""Covariances of the log global parameters of an AFM fit, and their summaries.

The inverse of the Hessian at the optimum, reduced to the five globals by a
Schur complement per curve, and the sandwich (robust) covariance clustered by
curve, H⁻¹ (Σ_c s_c s_cᵀ) H⁻¹ with s_c the profile score of curve c: the
default of `fit_afm`, since the samples of one curve are not independent
(correlated noise, model error). `uncertainty_table` and `bell_correlations`
read a covariance out for the result and the report.
"""

from __future__ import annotations

import numpy as np

from .problem import GLOBAL_NAMES

#: The Bell parameter pairs (rate, distance) whose correlation is checked.
BELL_PAIRS = (("alpha0", "dx_break"), ("alpha_end", "dx_end"))


#: |corr| above which a (rate, distance) pair is reported as not separately identified.
CORRELATION_LIMIT = 0.95


def _reduce(h_c, g_c, free, n_g):
    """Schur complement of one curve's locals: (H_gg - B A⁻¹ Bᵀ, g_g - B A⁻¹ g_l)."""
    h_gg, g_g = h_c[:n_g, :n_g], g_c[:n_g]
    if not free.any():
        return h_gg, g_g
    b = h_c[:n_g, n_g:][:, free]
    a = h_c[n_g:, n_g:][free][:, free]
    sol = np.linalg.solve(a, np.concatenate([b.T, g_c[n_g:][free][:, None]], axis=1))
    return h_gg - b @ sol[:, :n_g], g_g - b @ sol[:, n_g]


def covariance_from_hessians(h, free_l, n_g=5):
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
    if not np.all(w > 0.0):  # no minimum in some direction (a global at a bound): no CR2
        return np.full((n_g, n_g), np.nan)
    root_inv = v @ np.diag(w**-0.5) @ v.T
    meat = np.zeros((n_g, n_g))
    for s_c, sc in zip(infos, scores, strict=True):
        p_c = root_inv @ s_c @ root_inv
        lw, lv = np.linalg.eigh(np.eye(n_g) - p_c)
        adj = lv @ np.diag(np.clip(lw, 1e-6, None) ** -0.5) @ lv.T
        z = adj @ (root_inv @ sc)
        meat += np.outer(z, z)
    return root_inv @ meat @ root_inv


def uncertainty_table(cov, log_g, at_bound, available=True, names=GLOBAL_NAMES):
    """Per global parameter (`names`, the order of log θ_g): std of its log, the ± in its
    unit, whether it is at a bound, whether it is available (False, with NaN values, where
    the fit did not converge)."""
    std_log = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not available:
        std_log = np.full_like(std_log, np.nan)
    values = np.exp(np.asarray(log_g))
    return {
        n: {
            "std_log": float(s),
            "plus_minus": float(v * s),
            "at_bound": bool(b),
            "available": bool(available) and bool(np.isfinite(s)),
        }
        for n, s, v, b in zip(names, std_log, values, at_bound, strict=True)
    }


def bell_correlations(cov):
    """{"alpha0/dx_break": corr, "alpha_end/dx_end": corr} of the log parameters."""
    d = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    corr = cov / np.outer(d, d)
    idx = {n: i for i, n in enumerate(GLOBAL_NAMES)}  # Bell's five lead under every law
    return {f"{a}/{b}": float(corr[idx[a], idx[b]]) for a, b in BELL_PAIRS}
