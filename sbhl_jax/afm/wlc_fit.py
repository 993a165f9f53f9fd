"""The standard per-peak Marko-Siggia fit, as the usual AFM analysis tools do it.

Each rising branch j (from `preprocess`) is fitted on its own with
F(x) = kT/p_j [1/(4 (1 - x/L_j)^2) - 1/4 + x/L_j]   (Eq. 1, Marko & Siggia 1995)
by `scipy.optimize.curve_fit`, free (p_j, L_j) per peak: 2K parameters for K
peaks. It is the baseline a model with shared parameters is compared with.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from .preprocess import PreparedCurve


def _curve_fit():
    try:
        from scipy.optimize import curve_fit
    except ImportError as err:
        raise ImportError("the per-peak WLC fit needs scipy: pip install 'sbhl-jax[afm]'") from err
    return curve_fit


def marko_siggia(x, persistence_length, contour_length, kT=4.114):
    """Eq. (1): tension (pN) at extension x (nm) for p (nm) and L (nm); needs x < L."""
    z = np.asarray(x, dtype=float) / contour_length
    return kT / persistence_length * (0.25 / (1.0 - z) ** 2 - 0.25 + z)


@dataclasses.dataclass(frozen=True)
class BranchFit:
    """(p, L) of one branch with standard errors (nm) and its residuals (pN)."""

    persistence_length: float
    contour_length: float
    persistence_length_se: float
    contour_length_se: float
    residuals: np.ndarray


def fit_branch(
    extension, force, *, kT: float = 4.114, persistence_length: float = 0.4, contour_length=None
) -> BranchFit:
    """curve_fit of Eq. (1) to one rising branch; start values p and L (default: 1.1 max x).

    L is bounded above the largest extension of the branch, so the fit never
    crosses the pole at x = L; p in [1e-3, 1e3] nm.
    """
    x = np.asarray(extension, dtype=float)
    f = np.asarray(force, dtype=float)
    if x.shape != f.shape or x.ndim != 1 or x.size < 3:
        raise ValueError(f"fit_branch: need >= 3 points of extension and force, got {x.shape}")
    if not (np.isfinite(x).all() and np.isfinite(f).all()):
        raise ValueError("fit_branch: non-finite extension or force")
    x_max = float(np.max(x))
    if not x_max > 0.0:
        raise ValueError(f"fit_branch: the branch must reach positive extension, max {x_max} nm")
    l_lo = x_max * (1.0 + 1e-6)
    l0 = 1.1 * x_max if contour_length is None else float(contour_length)
    l0 = min(max(l0, l_lo * (1.0 + 1e-6)), 100.0 * x_max)
    p0 = min(max(persistence_length, 1e-3), 1e3)

    def model(x, p, length):
        return marko_siggia(x, p, length, kT)

    popt, pcov = _curve_fit()(
        model,
        x,
        f,
        p0=(p0, l0),
        bounds=((1e-3, l_lo), (1e3, 100.0 * x_max)),
        x_scale=(p0, l0),
        method="trf",
        maxfev=20000,
    )
    se = np.sqrt(np.clip(np.diag(pcov), 0.0, np.inf))
    return BranchFit(
        persistence_length=float(popt[0]),
        contour_length=float(popt[1]),
        persistence_length_se=float(se[0]),
        contour_length_se=float(se[1]),
        residuals=f - model(x, *popt),
    )


@dataclasses.dataclass(frozen=True)
class PerPeakWLCFit:
    """Per-peak (p, L) of every fitted branch, flattened over curves: arrays [K]."""

    curve: list[str]  # [K] curve name of each peak
    peak: np.ndarray  # [K] peak number within its curve
    persistence_length: np.ndarray  # [K] nm
    contour_length: np.ndarray  # [K] nm
    persistence_length_se: np.ndarray  # [K] nm
    contour_length_se: np.ndarray  # [K] nm
    n_points: np.ndarray  # [K] samples in each branch
    rms: np.ndarray  # [K] residual RMS of each branch, pN
    rms_total: float  # residual RMS over all fitted samples, pN
    n_params: int  # 2 per fitted peak
    n_skipped: int  # branches with fewer than min_points samples, not fitted

    def __len__(self) -> int:
        return int(self.peak.shape[0])


def fit_per_peak(
    prepared: PreparedCurve | Sequence[PreparedCurve],
    *,
    kT: float = 4.114,
    persistence_length: float = 0.4,
    min_points: int = 5,
) -> PerPeakWLCFit:
    """Fit Eq. (1) with free (p, L) to each rising branch of each prepared curve.

    Start values: p = `persistence_length`, L = the peak's inverted contour length.
    Only the samples of a branch with positive extension are used.
    """
    if isinstance(prepared, PreparedCurve):
        prepared = [prepared]
    rows, residuals, n_skipped = [], [], 0
    for pc in prepared:
        for j in range(len(pc.peaks)):
            x, f = pc.branch(j)
            keep = x > 0.0
            if keep.sum() < min_points:
                n_skipped += 1
                continue
            fit = fit_branch(
                x[keep],
                f[keep],
                kT=kT,
                persistence_length=persistence_length,
                contour_length=pc.peaks.contour_length[j],
            )
            residuals.append(fit.residuals)
            rows.append((pc.name, j, fit, int(keep.sum())))
    if not rows:
        raise ValueError("fit_per_peak: no branch with enough points to fit")
    all_res = np.concatenate(residuals)
    return PerPeakWLCFit(
        curve=[r[0] for r in rows],
        peak=np.array([r[1] for r in rows], dtype=int),
        persistence_length=np.array([r[2].persistence_length for r in rows]),
        contour_length=np.array([r[2].contour_length for r in rows]),
        persistence_length_se=np.array([r[2].persistence_length_se for r in rows]),
        contour_length_se=np.array([r[2].contour_length_se for r in rows]),
        n_points=np.array([r[3] for r in rows], dtype=int),
        rms=np.array([np.sqrt(np.mean(r[2].residuals ** 2)) for r in rows]),
        rms_total=float(np.sqrt(np.mean(all_res**2))),
        n_params=2 * len(rows),
        n_skipped=n_skipped,
    )
