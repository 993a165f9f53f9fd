"""Fit report of `fit_afm`: parameter table, residual RMS, rupture-force statistics, overlays.

Rupture statistics are judged event by event along each curve's own loading
history: under the fitted model the probability integral transform
u_k = 1 - exp(-H_k(x_k)) of every observed rupture is Uniform(0, 1) (H_k: the
cumulative Bell hazard since the previous rupture, or, for the end bond, over
the last segment); its Kolmogorov-Smirnov distance to uniform is reported. The
predicted rupture-force distribution is drawn the same way (θ ~ Exp(1) solved
for F* on each observed segment) and compared with the observed forces (two-sample KS).
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from .losses import _segment_forces, bond_hazards

#: Force grid (pN above the segment's start force) on which rupture forces are drawn.
_DRAW_SPAN = 800.0
_DRAW_POINTS = 161


def _event_hazards(params, la, xr, mask, speed, k_c):
    """Per event: the force at its start and at rupture, and the cumulative-hazard curve on a grid."""
    f_a, f_b = _segment_forces(xr, la, params)
    n = jnp.sum(mask)
    k = jnp.arange(xr.shape[0])
    n_b = jnp.where(mask, n - 1 - k, 0).astype(float)
    is_end = k == n - 1
    grid = f_a[:, None] + jnp.linspace(0.0, _DRAW_SPAN, _DRAW_POINTS)[None, :]

    def cum(f_lo, f_hi, la_k, nb_k, end_k):
        h_s, h_e = bond_hazards(f_lo, f_hi, la_k, params, speed, k_c)
        return jnp.where(end_k, h_e, nb_k * h_s)

    h_obs = cum(f_a, f_b, la, n_b, is_end)
    h_grid = jax.vmap(
        lambda g, la_k, nb_k, e: cum(jnp.full_like(g, g[0]), g, jnp.full_like(g, la_k), nb_k, e)
    )(grid, la, n_b, is_end)
    return f_b, h_obs, grid, h_grid


#: Compiled once per shape (not per call: a second fit of the same curves reuses it).
_event_hazards_batch = jax.jit(jax.vmap(_event_hazards, in_axes=(None, 0, 0, 0, 0, 0)))


def rupture_statistics(result, key=None, draws_per_event=20):
    """Observed rupture forces, their PIT values and model draws (numpy), pooled over curves."""
    from scipy import stats

    b = result.batch
    key = jax.random.PRNGKey(0) if key is None else key
    la = jnp.stack(
        [
            jnp.concatenate([jnp.asarray(a), 2.0 + 2.0 * b.rupture_extension[i, len(a) :]])
            for i, a in enumerate(result.available_lengths)
        ]
    )
    f_b, h_obs, grid, h_grid = _event_hazards_batch(
        result.params, la, b.rupture_extension, b.peak_mask, b.speed, b.spring_constant
    )
    mask = np.asarray(b.peak_mask)
    n = mask.sum(axis=1)
    is_end = np.arange(mask.shape[1])[None, :] == (n[:, None] - 1)
    f_obs = np.asarray(f_b)[mask]
    u = 1.0 - np.exp(-np.asarray(h_obs)[mask])
    theta = np.asarray(jax.random.exponential(key, (int(mask.sum()), draws_per_event)))
    hg = np.asarray(h_grid)[mask]
    gg = np.asarray(grid)[mask]
    draws = np.stack([np.interp(theta[j], hg[j], gg[j]) for j in range(hg.shape[0])])
    ends = is_end[mask]
    ks_pit = stats.kstest(u, "uniform")
    ks_f = stats.ks_2samp(f_obs, draws.ravel())
    return {
        "observed_force": f_obs,
        "is_end": ends,
        "pit": u,
        "predicted_force": draws,
        "ks_pit": (float(ks_pit.statistic), float(ks_pit.pvalue)),
        "ks_force": (float(ks_f.statistic), float(ks_f.pvalue)),
    }


def residual_rms(result):
    """RMS (pN) of data minus model over the points of the force-curve loss."""
    b = result.batch
    sq, n = 0.0, 0
    for i in range(len(result.names)):
        f = result.model_force(i)
        m = np.asarray(b.point_mask[i])
        sq += float(np.sum((f[m] - np.asarray(b.force[i])[m]) ** 2))
        n += int(m.sum())
    return float(np.sqrt(sq / max(n, 1)))


def fit_report(
    result,
    *,
    n_iter,
    n_iter_stage1,
    loss,
    seconds,
    seconds_fit,
    skipped,
    start,
    max_iter,
    converged=None,
    optimiser=None,
):
    """The report dict of a fit (JSON-serialisable); `optimiser`: its own numbers, merged in."""
    from .fit import GLOBAL_NAMES

    st = rupture_statistics(result)
    n_peaks = int(np.asarray(result.batch.peak_mask).sum())
    table = []
    for name in GLOBAL_NAMES:
        u = result.uncertainty[name]
        table.append(
            {
                "parameter": name,
                "value": float(getattr(result.params, name)),
                # None (JSON null) where the fit did not converge: no uncertainty is known
                "plus_minus": u["plus_minus"] if u.get("available", True) else None,
                "std_log10": u["std_log"] / np.log(10.0) if u.get("available", True) else None,
                "start": float(getattr(start, name)),
                "at_bound": u["at_bound"],
            }
        )
    return {
        "n_curves": len(result.names) + len(skipped),
        "n_fitted": len(result.names),
        "n_skipped": len(skipped),
        "skipped": list(skipped),
        "n_peaks": n_peaks,
        "n_parameters": len(GLOBAL_NAMES) + n_peaks,
        "table": table,
        "residual_rms_pN": residual_rms(result),
        "noise_pN_median": float(np.median(np.asarray(result.batch.noise))),
        "loss": loss,
        "iterations": n_iter,
        "iterations_stage1": n_iter_stage1,
        "converged": n_iter < max_iter if converged is None else converged,
        "uncertainty_available": all(u.get("available", True) for u in result.uncertainty.values()),
        "seconds": seconds,
        "seconds_fit": seconds_fit,
        "ks_pit": st["ks_pit"],
        "ks_rupture_force": st["ks_force"],
        "mean_rupture_force_observed_pN": float(np.mean(st["observed_force"])),
        "mean_rupture_force_predicted_pN": float(np.mean(st["predicted_force"])),
        "speed_nm_per_s": sorted({float(v) for v in np.asarray(result.batch.speed)}),
        **(optimiser or {}),
    }


_UNITS = {
    "persistence_length": "nm",
    "alpha0": "1/s",
    "dx_break": "nm",
    "alpha_end": "1/s",
    "dx_end": "nm",
}


def report_markdown(report: dict) -> str:
    """The parameter table and the summary numbers as markdown."""
    lines = [
        "| parameter | value | ± (1σ) | σ(log10) | start | unit |",
        "|---|---|---|---|---|---|",
    ]
    for row in report["table"]:
        flag = " (at bound)" if row["at_bound"] else ""
        pm = "n/a" if row["plus_minus"] is None else f"{row['plus_minus']:.2g}"
        sl = "n/a" if row["std_log10"] is None else f"{row['std_log10']:.2g}"
        lines.append(
            f"| {row['parameter']} | {row['value']:.4g}{flag} | {pm} | "
            f"{sl} | {row['start']:.4g} | {_UNITS[row['parameter']]} |"
        )
    lines.append("")
    if not report.get("converged", True):
        lines.append(
            f"- **not converged** ({report.get('result', 'max_iter reached')}): the values are "
            "where the optimiser stopped; uncertainties unavailable"
        )
    if report.get("n_unreadable"):
        lines.append(
            f"- {report['n_unreadable']} unreadable file(s) skipped: "
            + "; ".join(f"{u['file']} ({u['error']})" for u in report["unreadable_files"])
        )
    lines += [
        f"- curves: {report['n_fitted']} fitted, {report['n_skipped']} skipped (no peaks); "
        f"{report['n_peaks']} peaks; {report['n_parameters']} parameters",
        f"- residual RMS {report['residual_rms_pN']:.2f} pN (median noise estimate "
        f"{report['noise_pN_median']:.2f} pN)",
        f"- rupture statistics: KS(PIT vs uniform) D = {report['ks_pit'][0]:.3f} "
        f"(p = {report['ks_pit'][1]:.3g}); KS(observed vs predicted forces) D = "
        f"{report['ks_rupture_force'][0]:.3f} (p = {report['ks_rupture_force'][1]:.3g})",
        f"- {report['iterations_stage1']} + {report['iterations']} "
        f"{'L-BFGS' if report.get('method') == 'lbfgs' else 'Newton'} iterations, "
        f"{report['seconds']:.1f} s",
    ]
    return "\n".join(lines)


def save_report(report: dict, directory) -> None:
    """report.json and report.md into `directory`."""
    d = pathlib.Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    (d / "report.json").write_text(json.dumps(report, indent=2))
    (d / "report.md").write_text(report_markdown(report) + "\n")


def plot_overlay(result, indices=None, path=None, stats=None):
    """Data and model of a few fitted curves, and observed vs predicted rupture forces."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = result.batch
    indices = list(range(min(4, len(result.names)))) if indices is None else list(indices)
    stats = rupture_statistics(result) if stats is None else stats
    fig, axes = plt.subplots(1, len(indices) + 1, figsize=(3.6 * (len(indices) + 1), 3.2))
    for ax, i in zip(axes[:-1], indices, strict=False):
        m = np.asarray(b.point_mask[i])
        x = np.asarray(b.extension[i])
        ax.plot(x, np.asarray(b.force[i]), ".", ms=1.5, color="0.6", label="data")
        xs = np.linspace(0.0, x[m].max(), 1500)
        ax.plot(xs, result.model_force(i, xs), "r-", lw=1.0, label="model")
        ax.set_title(result.names[i], fontsize=8)
        ax.set_xlabel("extension (nm)")
        ax.set_ylabel("force (pN)")  # on every panel: each has its own force scale
        ax.set_xlim(0.0, x[m].max())
    axes[0].legend(fontsize=7)
    ax = axes[-1]
    bins = np.linspace(0, max(stats["observed_force"].max(), 1.0) * 1.2, 30)
    ax.hist(stats["observed_force"], bins=bins, density=True, alpha=0.5, label="observed")
    ax.hist(
        stats["predicted_force"].ravel(), bins=bins, density=True, histtype="step", label="model"
    )
    ax.set_xlabel("rupture force (pN)")
    ax.set_ylabel("probability density (1/pN)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    if path is not None:
        pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=130)
    return fig
