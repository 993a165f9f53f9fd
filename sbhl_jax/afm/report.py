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

from .covariance import CORRELATION_LIMIT, bell_correlations
from .events import event_statistics
from .problem import GLOBAL_NAMES, HETEROGENEOUS, curve_loss_terms, fitted_spreads, spread_array


def _padded(result):
    k = result.batch.peak_mask.shape[1]
    return np.stack(
        [np.pad(a, (0, k - len(a)), constant_values=1.0) for a in result.available_lengths]
    )


def _curve_values(result):
    """{name: [C]}: each curve's own value of b (the global one where it has none) and of
    every other global fitted per curve."""
    b = np.full(len(result.names), float(result.params.persistence_length))
    return {"persistence_length": b, **(result.curve_values or {})}


def rupture_statistics(result, key=None, draws_per_event=20):
    """Observed rupture forces, their PIT values and model draws (numpy), pooled over curves."""
    from scipy import stats  # optional heavy dependency: imported where it is needed

    key = jax.random.PRNGKey(0) if key is None else key
    ev = event_statistics(result.params, _curve_values(result), _padded(result), result.batch)
    mask = ev["mask"]
    f_obs = ev["force"][mask]
    u = ev["pit"][mask]
    theta = np.asarray(jax.random.exponential(key, (int(mask.sum()), draws_per_event)))
    hg = ev["h_grid"][mask]
    gg = ev["grid"][mask]
    draws = np.stack([np.interp(theta[j], hg[j], gg[j]) for j in range(hg.shape[0])])
    ends = ev["is_end"][mask]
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


def information_criteria(result):
    """Data NLL, parameter count, AIC and BIC of a fit (the same data for every variant).

    NLL = Σ_curves [force-curve loss + Σ_j log(σ_c √(2π)) + rupture NLL], the prior of
    the b_c left out: every b_c (and f_c, L_k) is counted as a parameter, so AIC = 2 NLL +
    2k and BIC = 2 NLL + k ln n compare variants as fits of fixed effects (conservative for
    the hierarchical ones, whose b_c are shrunk). n: force samples + ruptures.
    """
    pr = result.problem
    b = result.batch
    spread = spread_array(pr.layout, fitted_spreads(pr.layout, result.spreads))
    fl, nll, _ = _terms_jit(
        jnp.asarray(result.theta_g), jnp.asarray(result.theta_l), b, pr.model, spread, pr.layout
    )
    n_pts = np.asarray(b.point_mask).sum(axis=1)
    const = float(np.sum(n_pts * np.log(np.asarray(b.noise) * np.sqrt(2.0 * np.pi))))
    data_nll = float(np.sum(fl) + np.sum(nll)) + const
    n_c = len(result.names)
    n_peaks = int(np.asarray(b.peak_mask).sum())
    k = len(pr.names) + n_peaks + n_c * int(pr.layout.offset)
    k += (n_c + 1) * len(pr.layout.per_curve)  # each per-curve global's values and spread
    n = int(n_pts.sum()) + n_peaks
    return {
        "data_nll": data_nll,
        "n_parameters": int(k),
        "n_observations": n,
        "aic": 2.0 * data_nll + 2.0 * k,
        "bic": 2.0 * data_nll + k * np.log(n),
    }


def _heterogeneity(result) -> tuple:
    """The rate prefactors `result` fitted per curve (`Layout.heterogeneity`)."""
    return () if result.problem is None else tuple(result.problem.layout.heterogeneity)


def _global_names(result) -> tuple:
    """The fitted global parameters of `result`, in the order of its log θ_g."""
    return GLOBAL_NAMES if result.problem is None else result.problem.names


def _terms(log_g, theta_l, batch, model, spread, layout):
    return jax.vmap(curve_loss_terms, in_axes=(None, 0, 0, None, None, None))(
        log_g, theta_l, batch, model, spread, layout
    )


_terms_jit = jax.jit(_terms, static_argnames=("layout",))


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
    bootstrap=None,
    cross_validation=None,
    notes=(),
):
    """The report dict of a fit (JSON-serialisable); `optimiser`: its own numbers, merged in.

    The ± of the table is the default method's (`result.uncertainty_method`);
    `uncertainty_methods` has the std of every log parameter by each method.
    """
    st = rupture_statistics(result)
    n_peaks = int(np.asarray(result.batch.peak_mask).sum())
    table = _parameter_table(result, start)
    # None (JSON null) where a method's covariance is unavailable (NaN: not converged)
    methods = {
        m: {
            n: float(np.sqrt(max(c[i, i], 0.0))) if np.isfinite(c[i, i]) else None
            for i, n in enumerate(_global_names(result))
        }
        for m, c in result.covariances.items()
    }
    corr = {
        k: (r if np.isfinite(r) else None)
        for k, r in bell_correlations(result.covariances[result.uncertainty_method]).items()
    }
    notes = list(notes) + _correlation_notes(corr)
    ic = information_criteria(result) if result.problem is not None else {}
    law = result.params.kinetics
    rep = {
        "variant": result.variant,
        # the DHS law's shape ν, held by the fit (Bell's reports carry no entry)
        **({"kinetics": {"law": law, "nu": float(result.params.nu)}} if law != "bell" else {}),
        # the rate prefactors fitted per curve (reports without carry no entry)
        **({"heterogeneity": list(het)} if (het := _heterogeneity(result)) else {}),
        # what the detachment's likelihood is conditioned on (`fit_afm(end_bond=...)`)
        "end_bond": "after_loops" if result.problem is None else result.problem.layout.end_bond,
        "n_curves": len(result.names) + len(skipped),
        "n_fitted": len(result.names),
        "n_skipped": len(skipped),
        "skipped": list(skipped),
        "n_peaks": n_peaks,
        "n_parameters": ic.get("n_parameters", len(_global_names(result)) + n_peaks),
        "table": table,
        "uncertainty_method": result.uncertainty_method,
        "uncertainty_methods_std_log": methods,
        "bell_correlation": corr,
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
        **{k: v for k, v in ic.items() if k != "n_parameters"},
        **(optimiser or {}),
    }
    _add_per_curve_and_refits(rep, result, bootstrap, cross_validation)
    rep["notes"] = notes
    return rep


def _parameter_table(result, start):
    """The report's rows of the global parameters: value, ±, σ(log10), start, at bound."""
    table = []
    for name in _global_names(result):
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
    return table


def _correlation_notes(corr):
    """A note per (rate, distance) pair whose |correlation| exceeds CORRELATION_LIMIT."""
    notes = []
    for pair, r in corr.items():
        if r is not None and abs(r) > CORRELATION_LIMIT:
            notes.append(
                f"{pair}: correlation {r:.3f} (|corr| > {CORRELATION_LIMIT}): rate and distance are "
                "not separately identified (at one pulling speed only a combination is); "
                "fit curves at several speeds to separate them"
            )
    return notes


def _add_per_curve_and_refits(rep, result, bootstrap, cross_validation):
    """Into `rep`: the per-curve b_c and f_c quantiles, the bootstrap's and the
    cross-validation's numbers (where the fit has them)."""
    for name, s in (result.spreads or {}).items():
        rep[f"{name}_spread_log"] = float(s)
        q = np.percentile(result.curve_values[name], [5, 25, 50, 75, 95])
        unit = "nm" if name == "persistence_length" else "per_s"
        rep[f"{name}_per_curve_quantiles_{unit}"] = [float(x) for x in q]
    if result.offsets is not None:
        q = np.percentile(result.offsets, [5, 25, 50, 75, 95])
        rep["offset_per_curve_quantiles_pN"] = [float(x) for x in q]
    if bootstrap is not None:
        rep["bootstrap"] = {k: bootstrap[k] for k in ("n_resamples", "n_not_converged", "seconds")}
        if bootstrap["spread"] is not None:
            rep["bootstrap"]["spread_std_log"] = float(np.std(np.log(bootstrap["spread"])))
        for name, s in (bootstrap.get("spreads") or {}).items():
            if name != "persistence_length":
                rep["bootstrap"][f"{name}_spread_std_log"] = float(np.std(np.log(s)))
    if cross_validation is not None:
        cv = cross_validation
        rep["cross_validation"] = {
            "folds": cv["folds"],
            "n_ruptures": int(cv["pit"].size),
            "ks_pit": cv["ks"],
            "misfit": cv["misfit"],
            "pit_histogram": cv["pit_histogram"],
            "n_without_median": cv["n_without_median"],
            "n_not_converged": cv["n_not_converged"],
            "seconds": cv["seconds"],
            "pit": [float(u) for u in cv["pit"]],
        }


_UNITS = {
    "persistence_length": "nm",
    "alpha0": "1/s",
    "dx_break": "nm",
    "alpha_end": "1/s",
    "dx_end": "nm",
}


def variant_table_markdown(rows) -> str:
    """The model-variant table (`variants.compare_variants` rows) as markdown."""
    lines = [
        "| variant | residual RMS (pN) | ratio to per-peak | parameters | AIC | BIC | ΔAIC | ΔBIC |",
        "|---|---|---|---|---|---|---|---|",
    ]
    fitted = [r for r in rows if r.get("aic") is not None]
    aic0 = min(r["aic"] for r in fitted) if fitted else 0.0
    bic0 = min(r["bic"] for r in fitted) if fitted else 0.0
    for r in rows:
        name = r["variant"] + "".join(f", heterogeneous {n}" for n in r.get("heterogeneity", ()))
        if r.get("aic") is None:
            lines.append(
                f"| {name} | {r['rms_pN']:.2f} | 1 | {r['n_parameters']} | - | - | - | - |"
            )
        else:
            lines.append(
                f"| {name} | {r['rms_pN']:.2f} | {r['ratio']:.3f} | {r['n_parameters']} | "
                f"{r['aic']:.1f} | {r['bic']:.1f} | {r['aic'] - aic0:.1f} | {r['bic'] - bic0:.1f} |"
            )
    return "\n".join(lines)


def _num(value, fmt) -> str:
    """A number of the report as text; "n/a" where it is unavailable (None or NaN)."""
    if value is None or not np.isfinite(value):
        return "n/a"
    return format(value, fmt)


def _per_curve_lines(report: dict) -> list:
    """The report's lines of the per-curve parameters: b_c, heterogeneous rates, offsets."""
    lines = []
    if "persistence_length_spread_log" in report:
        q = report["persistence_length_per_curve_quantiles_nm"]
        lines.append(
            f"- hierarchical b: median {report['table'][0]['value']:.4g} nm, spread s = "
            f"{report['persistence_length_spread_log']:.3g} (log units); per-curve b quartiles "
            f"{q[1]:.3g}-{q[3]:.3g} nm"
        )
    for name in HETEROGENEOUS:
        if f"{name}_spread_log" in report:
            q = report[f"{name}_per_curve_quantiles_per_s"]
            row = next(r for r in report["table"] if r["parameter"] == name)
            lines.append(
                f"- heterogeneous {name}: median {row['value']:.4g} 1/s, spread s = "
                f"{report[f'{name}_spread_log']:.3g} (log units); per-curve quartiles "
                f"{q[1]:.3g}-{q[3]:.3g} 1/s"
            )
    if "offset_per_curve_quantiles_pN" in report:
        q = report["offset_per_curve_quantiles_pN"]
        lines.append(f"- per-curve force offsets: quartiles {q[1]:.3g} to {q[3]:.3g} pN")
    return lines


def _cross_validation_lines(cv) -> list:
    """The report's lines of the cross-validated PIT (none where it was not run)."""
    lines = []
    if cv:
        lines.append(
            f"- {cv['folds']}-fold cross-validated PIT of {cv['n_ruptures']} held-out ruptures: "
            f"KS D = {cv['ks_pit'][0]:.3f}, p = {cv['ks_pit'][1]:.3g} (goal p > 0.01)"
        )
        lines.append(
            "  - PIT histogram (tenths, 0.10 each if calibrated): "
            + " ".join(f"{x:.2f}" for x in cv["pit_histogram"])
        )
        for r in cv["misfit"]:
            lo, hi = r["predicted_median_pN"]
            lines.append(
                f"  - predicted median {lo:.0f}-{hi:.0f} pN ({r['n']}): mean PIT "
                f"{r['mean_pit']:.2f}, "
                f"{100 * r['below_0.1']:.0f} % below 0.1, {100 * r['above_0.9']:.0f} % above 0.9: "
                f"{r['reading']}"
            )
    return lines


def report_markdown(report: dict) -> str:
    """The parameter table and the summary numbers as markdown."""
    methods = report.get("uncertainty_methods_std_log", {})
    names = [m for m in ("sandwich", "bootstrap", "hessian") if m in methods]
    default = report.get("uncertainty_method", "hessian")
    lines = [
        f"Variant: {report.get('variant', 'shared')}"
        + "".join(f", heterogeneous {n}" for n in report.get("heterogeneity", ()))
        + (
            "; end bond over the whole curve"
            if report.get("end_bond") == "whole_curve"
            else "; end bond from the last loop on"
        )
        + f"; ± by the {default} covariance.",
        "",
        "| parameter | value | ± (1σ) | σ(log10) | "
        + "".join(f"σ(ln) {m} | " for m in names)
        + "start | unit |",
        "|---|---|---|---|" + "---|" * len(names) + "---|---|",
    ]
    for row in report["table"]:
        flag = " (at bound)" if row["at_bound"] else ""
        pm = _num(row["plus_minus"], ".2g")
        sl = _num(row["std_log10"], ".2g")
        other = "".join(f"{_num(methods[m][row['parameter']], '.2g')} | " for m in names)
        lines.append(
            f"| {row['parameter']} | {row['value']:.4g}{flag} | {pm} | "
            f"{sl} | {other}{row['start']:.4g} | {_UNITS[row['parameter']]} |"
        )
    lines.append("")
    if not report.get("converged", True):
        lines.append(
            f"- **not converged** ({report.get('result', 'max_iter reached')}): the values are "
            "where the optimiser stopped; uncertainties unavailable (every method)"
        )
    if report.get("n_unreadable"):
        lines.append(
            f"- {report['n_unreadable']} unreadable file(s) skipped: "
            + "; ".join(f"{u['file']} ({u['error']})" for u in report["unreadable_files"])
        )
    if report.get("n_duplicate_measurements"):
        lines.append(
            f"- {report['n_duplicate_measurements']} measurement(s) read twice, fitted once: "
            + "; ".join(f"{d['dropped']} = {d['kept']}" for d in report["duplicate_measurements"])
        )
    lines += [
        f"- curves: {report['n_fitted']} fitted, {report['n_skipped']} skipped (no peaks); "
        f"{report['n_peaks']} peaks; {report['n_parameters']} parameters",
    ]
    lines += _per_curve_lines(report)
    if "bell_correlation" in report:
        lines.append(
            "- Bell-parameter correlations (log): "
            + ", ".join(f"{k} {_num(v, '+.3f')}" for k, v in report["bell_correlation"].items())
        )
    if "aic" in report:
        lines.append(
            f"- data NLL {report['data_nll']:.1f}; AIC {report['aic']:.1f}; BIC {report['bic']:.1f} "
            f"({report['n_observations']} observations)"
        )
    lines += [
        f"- residual RMS {report['residual_rms_pN']:.2f} pN (median noise estimate "
        f"{report['noise_pN_median']:.2f} pN)",
        f"- rupture statistics (in-sample): KS(PIT vs uniform) D = {report['ks_pit'][0]:.3f} "
        f"(p = {report['ks_pit'][1]:.3g}); KS(observed vs predicted forces) D = "
        f"{report['ks_rupture_force'][0]:.3f} (p = {report['ks_rupture_force'][1]:.3g})",
    ]
    lines += _cross_validation_lines(report.get("cross_validation"))
    if "bootstrap" in report:
        bs = report["bootstrap"]
        lines.append(
            f"- bootstrap: {bs['n_resamples']} resamples of whole curves, "
            f"{bs['n_not_converged']} not converged, {bs['seconds']:.0f} s"
        )
    if "variant_table" in report:
        lines += ["", "Model variants (residual on the per-peak fit's samples):", ""]
        lines.append(variant_table_markdown(report["variant_table"]))
    for note in report.get("notes", []):
        lines.append(f"- note: {note}")
    lines.append(
        f"- {report['iterations_stage1']} + {report['iterations']} "
        f"{'L-BFGS' if report.get('method') == 'lbfgs' else 'Newton'} iterations, "
        f"{report['seconds']:.1f} s"
    )
    return "\n".join(lines)


def save_report(report: dict, directory) -> None:
    """report.json and report.md into `directory`."""
    d = pathlib.Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    (d / "report.json").write_text(json.dumps(report, indent=2))
    (d / "report.md").write_text(report_markdown(report) + "\n")


def plot_overlay(result, indices=None, path=None, stats=None):
    """Data and model of a few fitted curves, and observed vs predicted rupture forces."""
    import matplotlib  # optional heavy dependency: imported where it is needed

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    b = result.batch
    indices = list(range(min(4, len(result.names)))) if indices is None else list(indices)
    stats = rupture_statistics(result) if stats is None else stats
    cv = result.report.get("cross_validation") if result.report else None
    n_extra = 2 if cv else 1
    fig, axes = plt.subplots(
        1, len(indices) + n_extra, figsize=(3.6 * (len(indices) + n_extra), 3.2)
    )
    for ax, i in zip(axes[: len(indices)], indices, strict=False):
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
    ax = axes[len(indices)]
    bins = np.linspace(0, max(stats["observed_force"].max(), 1.0) * 1.2, 30)
    ax.hist(stats["observed_force"], bins=bins, density=True, alpha=0.5, label="observed")
    ax.hist(
        stats["predicted_force"].ravel(), bins=bins, density=True, histtype="step", label="model"
    )
    ax.set_xlabel("rupture force (pN)")
    ax.set_ylabel("probability density (1/pN)")
    ax.legend(fontsize=7)
    if cv:
        ax = axes[-1]
        ax.hist(cv["pit"], bins=np.linspace(0.0, 1.0, 11), density=True, alpha=0.6)
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_xlabel(f"held-out PIT ({cv['folds']}-fold)")
        ax.set_ylabel("probability density (uniform: 1)")
        ax.set_title(f"KS D = {cv['ks_pit'][0]:.3f}, p = {cv['ks_pit'][1]:.2g}", fontsize=8)
    fig.tight_layout()
    if path is not None:
        pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=130)
    return fig
