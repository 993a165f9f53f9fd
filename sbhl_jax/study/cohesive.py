"""The interface's cohesive law, for finite-element codes (the use the paper gives Fig. 8).

The traction per unit length of interface is f_avg = F_int / L_f (pN/nm) and the
slip the pulled edge's displacement u0 (nm). Per density, `traction_slip`
puts every seed's curve on one slip grid (mean, std, min, max over seeds), and
`fit_bilinear` fits the standard bilinear law to the mean:

    T(δ) = T_max δ / δ_0                      for δ <= δ_0
         = T_max (δ_f - δ) / (δ_f - δ_0)      for δ_0 < δ <= δ_f, 0 beyond,

whose fracture energy is G = T_max δ_f / 2 (pN·nm per nm of interface). For
fixed (δ_0, δ_f) the law is linear in T_max, so T_max is solved exactly and
(δ_0, δ_f) found on a grid refined twice around the best point.
"""

from __future__ import annotations

import numpy as np

from ..chain.config import ChainConfig
from ..chain.fibril import FibrilParams
from ..params import PopulationParams

#: columns of the fitted-law table (units in FIT_UNITS)
FIT_FIELDS = (
    "peak_traction",
    "slip_at_peak",
    "slip_at_failure",
    "fracture_energy",
    "curve_energy",
    "rms_residual",
)
FIT_UNITS = {
    "peak_traction": "pN/nm",
    "slip_at_peak": "nm",
    "slip_at_failure": "nm",
    "fracture_energy": "pN·nm/nm",
    "curve_energy": "pN·nm/nm",
    "rms_residual": "pN/nm",
}


def traction_slip(runs, n_points: int = 400):
    """Seed statistics of f_avg against u0 on a common grid.

    `runs`: results (or cached runs) with `edge_displacement`, `f_avg` and
    `n_outputs`. Each curve is read up to its last output; past a seed's last
    slip its traction is 0 (detached). Returns a dict of arrays [n_points]:
    slip (nm) and mean, std, min, max traction (pN/nm).
    """
    curves = []
    for r in runs:
        k = int(np.asarray(r.n_outputs))
        u = np.asarray(r.edge_displacement, float)[:k]
        f = np.asarray(r.f_avg, float)[:k]
        u, keep = np.unique(u, return_index=True)  # u0 grows with time: unique in order
        curves.append((u, f[keep]))
    if not curves:
        raise ValueError("traction_slip needs at least one run")
    top = max(u[-1] for u, _ in curves)
    slip = np.linspace(0.0, top, n_points)
    table = np.stack([np.interp(slip, u, f, right=0.0) for u, f in curves])
    return {
        "slip": slip,
        "mean": table.mean(0),
        "std": table.std(0, ddof=1) if len(curves) > 1 else np.zeros_like(slip),
        "min": table.min(0),
        "max": table.max(0),
        "n_seeds": len(curves),
    }


def bilinear(slip, peak_traction, slip_at_peak, slip_at_failure):
    """The bilinear law T(δ) (module docstring), for arrays of δ."""
    d = np.asarray(slip, float)
    up = peak_traction * d / slip_at_peak
    down = peak_traction * (slip_at_failure - d) / (slip_at_failure - slip_at_peak)
    return np.where(d <= slip_at_peak, up, np.clip(down, 0.0, None))


def study_config(
    density: float, n_bonds: int = 8, mineralization: float = 1.0, n_blocks: int = 100
):
    """The chain of a cohesive-law run: the paper's Fig. 8 case at one density (blocks of
    20 nm), built as `experiments/parametric_study.py` builds it, so the two share stored runs."""

    return ChainConfig(
        fibril=FibrilParams(
            n_blocks=int(n_blocks),
            length=20.0 * int(n_blocks),
            mineralization=float(mineralization),
        ),
        population=PopulationParams(density=float(density), n_bonds=int(n_bonds)),
    )


def _shape(slip, d0, df):
    return bilinear(slip, 1.0, d0, df)


def fit_bilinear(slip, traction) -> dict:
    """Least-squares bilinear law through a traction-slip curve (FIT_FIELDS; energies per
    nm of interface: `fracture_energy` the law's, `curve_energy` the curve's own area)."""
    slip, traction = np.asarray(slip, float), np.asarray(traction, float)
    if slip.size < 4 or not np.any(traction > 0):
        raise ValueError(
            "fit_bilinear needs a curve with at least 4 points and a positive traction"
        )
    top = slip[-1]

    def solve(d0, df):
        g = _shape(slip, d0, df)
        gg = float(g @ g)
        t = float(g @ traction) / gg if gg > 0 else 0.0
        return t, float(np.sum((t * g - traction) ** 2))

    # a coarse grid over the whole slip range, then twice refined around its best point
    d0s = np.linspace(top / 200, top, 60)
    dfs = np.linspace(top / 100, top * 1.2, 60)
    best = None
    for _ in range(3):
        for d0 in d0s:
            for df in dfs:
                if df <= d0 * (1 + 1e-9):
                    continue
                t, sse = solve(d0, df)
                if best is None or sse < best[0]:
                    best = (sse, t, d0, df)
        _, _, d0, df = best
        w0, wf = (d0s[1] - d0s[0]) * 2, (dfs[1] - dfs[0]) * 2
        d0s = np.linspace(max(d0 - w0, top / 1000), d0 + w0, 41)
        dfs = np.linspace(max(df - wf, top / 1000), df + wf, 41)
    sse, t, d0, df = best
    return {
        "peak_traction": t,
        "slip_at_peak": d0,
        "slip_at_failure": df,
        "fracture_energy": 0.5 * t * df,
        "curve_energy": float(np.sum(0.5 * (traction[1:] + traction[:-1]) * np.diff(slip))),
        "rms_residual": float(np.sqrt(sse / slip.size)),
    }
