"""The model variants of `fit_afm` side by side: residual against the per-peak WLC fits, AIC, BIC.

Every variant is fitted to the same samples (points="branches": the rising branches
the per-peak fit uses) and the same ruptures, so their data NLLs are comparable
(`report.information_criteria`); the residual RMS of each is measured on exactly
the per-peak fit's samples (branches of >= min_points samples with x > 0), the
ratio to the per-peak fits' RMS being the issue-15 target (<= 1.2 with fewer
parameters than the per-peak fits' two per peak).
"""

from __future__ import annotations

import warnings

import numpy as np

from .fit import VARIANTS, fit_afm
from .wlc_fit import fit_per_peak


def branch_samples(prepared, min_points=5):
    """Per branch of each prepared curve, (curve name, x, F) of the samples `fit_per_peak` fits."""
    out = []
    for pc in prepared:
        for j in range(len(pc.peaks)):
            x, f = pc.branch(j)
            keep = x > 0.0
            if keep.sum() >= min_points:
                out.append((pc.name, x[keep], f[keep]))
    return out


def branch_rms(result, samples):
    """RMS (pN) of data minus a fit's model (offset included) on `branch_samples`."""
    by_name = {n: i for i, n in enumerate(result.names)}
    grouped = {}
    for name, x, f in samples:  # one model evaluation per curve, not per branch
        grouped.setdefault(name, []).append((x, f))
    sq, n = 0.0, 0
    for name, branches in grouped.items():
        x = np.concatenate([b[0] for b in branches])
        f = np.concatenate([b[1] for b in branches])
        sq += float(np.sum((result.model_force(by_name[name], x) - f) ** 2))
        n += x.size
    return float(np.sqrt(sq / n))


def compare_variants(prepared, *, variants=tuple(VARIANTS), min_points=5, **fit_kwargs):
    """Fit each variant to prepared curves and the per-peak WLC fits for reference.

    prepared: `PreparedCurve`s (`sb.afm.prepare_curves(...).curves`); fit_kwargs go to
    `fit_afm` (points="branches" unless given). Returns {"rows": one dict per variant
    (variant, rms_pN, ratio, n_parameters, data_nll, aic, bic) then the per-peak row
    (aic None), "fits": {variant: AFMFitResult}, "per_peak": the PerPeakWLCFit}.
    """
    fit_kwargs = {"points": "branches", **fit_kwargs}
    samples = branch_samples(prepared, min_points)
    per_peak = fit_per_peak(prepared, min_points=min_points)
    rows, fits = [], {}
    for v in variants:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            res = fit_afm(prepared, variant=v, **fit_kwargs)
        rms = branch_rms(res, samples)
        rep = res.report
        rows.append(
            {
                "variant": v,
                # the rate prefactors fitted per curve in every row (fit_kwargs'), if any
                **({"heterogeneity": rep["heterogeneity"]} if "heterogeneity" in rep else {}),
                "rms_pN": rms,
                "ratio": rms / per_peak.rms_total,
                "n_parameters": rep["n_parameters"],
                "data_nll": rep["data_nll"],
                "aic": rep["aic"],
                "bic": rep["bic"],
                "persistence_length_nm": float(res.params.persistence_length),
                "spread": res.spread,
                "converged": rep["converged"],
                "seconds": rep["seconds"],
            }
        )
        fits[v] = res
    rows.append(
        {
            "variant": "per-peak WLC (free p, L per peak)",
            "rms_pN": per_peak.rms_total,
            "ratio": 1.0,
            "n_parameters": per_peak.n_params,
            "data_nll": None,
            "aic": None,
            "bic": None,
        }
    )
    return {"rows": rows, "fits": fits, "per_peak": per_peak}
