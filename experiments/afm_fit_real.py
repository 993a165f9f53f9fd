"""The global fit of the polymer model to the 104 CNGA1 curves and the 5 JPK curves.

For each data set: the fitted b, α0, Δx_f, α_e, Δx_e with the fit's default ± (the
curve-clustered sandwich; the Hessian's with 5 curves or fewer);
the residual RMS of the global fit and of the standard per-peak Marko-Siggia fit
(`sb.afm.fit_per_peak`, scipy curve_fit, 2 parameters per peak) on exactly the
same samples (the rising branches with x > 0, branches of >= 5 samples) and
the parameter count of each; the KS statistic and p of the observed rupture
forces against those the fitted model predicts. The global model is fitted
twice: on the branch samples (points="branches", the per-peak fit's data) and
on the whole curve (the default: contact region, plateaus and tail included).
A third RMS separates the cost of a shared b from that of the rupture
likelihood: each branch refitted by curve_fit with p fixed at the global b
(L free, 1 parameter per peak, no rupture term); a fourth, one p per curve and L
free per branch, how much of the per-peak fit's advantage is per-molecule variation of p;
a fifth and sixth, one shared p with per-curve nuisances that a global model could
carry (a force offset per curve: the baseline and any constant background such as
the CNGA1 membrane plateau; and that plus a contact-point shift per curve), with p
fitted by a bounded 1-D search over the summed per-curve least squares.

Writes results/afm_fit/{cnga1,jpk}/report.{json,md}, overlay PNGs and
docs/figures/afm_fit.png. Speed: CNGA1 files do not say; 500 nm/s is assumed
(the rates scale with it). `python experiments/afm_fit_real.py [n_curves]`.
"""

import json
import pathlib
import shutil
import sys
import time
import warnings

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
import sbhl_jax as sb  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "afm" / "fodis"
OUT = ROOT / "results" / "afm_fit"
N = int(sys.argv[1]) if len(sys.argv) > 1 else None
START = sb.PolymerParams(formation=False, persistence_length=0.4)
MIN_POINTS = 5  # fit_per_peak's default: shorter branches are not fitted, not counted
UNITS = {
    "persistence_length": "nm",
    "alpha0": "1/s",
    "dx_break": "nm",
    "alpha_end": "1/s",
    "dx_end": "nm",
}


def branch_samples(prepared):
    """Per curve and branch, the (x, F) samples the per-peak fit uses (the library's)."""
    return sb.afm.variants.branch_samples(prepared, min_points=MIN_POINTS)


def branch_rms(res, samples):
    """RMS (pN) of data minus the global model on the per-peak fit's samples."""
    by_name = {n: i for i, n in enumerate(res.names)}
    sq, n = 0.0, 0
    for name, x, f in samples:
        m = res.model_force(by_name[name], x)
        sq += float(np.sum((m - f) ** 2))
        n += x.size
    return float(np.sqrt(sq / n)), n


def fixed_b_rms(samples, b, kT):
    """RMS (pN) of per-branch Marko-Siggia fits with p fixed at b (L free: 1 parameter each)."""
    from scipy.optimize import curve_fit

    sq, n = 0.0, 0
    for _, x, f in samples:
        l_lo = x.max() * (1.0 + 1e-6)
        l0 = min(max(1.2 * x.max(), 1.001 * l_lo), 99.0 * x.max())
        (length,), _ = curve_fit(
            lambda x, length: sb.afm.marko_siggia(x, b, length, kT),
            x,
            f,
            p0=(l0,),
            bounds=((l_lo,), (100.0 * x.max(),)),
            method="trf",
        )
        sq += float(np.sum((f - sb.afm.marko_siggia(x, b, length, kT)) ** 2))
        n += x.size
    return float(np.sqrt(sq / n))


def _by_curve(samples):
    """{curve name: [(x, F) of each branch]}: the samples of `branch_samples` grouped by curve."""
    by_curve = {}
    for name, x, f in samples:
        by_curve.setdefault(name, []).append((x, f))
    return by_curve


def per_curve_b_rms(samples, kT):
    """RMS (pN) of Marko-Siggia fits with one p per curve (molecule) and L free per branch.

    L_j = x_max,j (1 + e^v_j) keeps every branch off the pole. Returns (rms, parameters).
    """
    from scipy.optimize import least_squares

    by_curve = _by_curve(samples)
    sq, n, n_par = 0.0, 0, 0
    for branches in by_curve.values():

        def residuals(u, branches=branches):
            p = np.exp(u[0])
            return np.concatenate(
                [
                    f - sb.afm.marko_siggia(x, p, x.max() * (1.0 + np.exp(v)), kT)
                    for (x, f), v in zip(branches, u[1:], strict=True)
                ]
            )

        u0 = np.concatenate([[np.log(0.4)], np.full(len(branches), np.log(0.2))])
        r = least_squares(residuals, u0, method="trf").fun
        sq += float(np.sum(r**2))
        n += r.size
        n_par += 1 + len(branches)
    return float(np.sqrt(sq / n)), n_par


#: Bound (nm) of the per-curve contact shift in `offset_rms`: a contact point is
#: uncertain by a few nm; a shift that reaches this bound is not a contact correction.
CONTACT_SHIFT_MAX = 20.0


def offset_rms(samples, kT, contact=False):
    """RMS (pN) of Marko-Siggia fits with one p shared by all curves, L free per branch and,
    per curve, a force offset f_c (and, with contact, a contact shift δ_c, |δ_c| <= 20 nm):
    F = F_MS(x + δ_c; p, L_j) + f_c. p by a bounded search on log p in [0.1, 1] nm.

    Returns (rms, p, parameters, curves with δ_c at its bound).
    """
    from scipy.optimize import least_squares, minimize_scalar

    by_curve = _by_curve(samples)
    n_off = 2 if contact else 1

    def fit_curve(branches, p):
        nb = len(branches)

        def residuals(u):
            dx = u[nb + 1] if contact else 0.0
            return np.concatenate(
                [
                    f
                    - sb.afm.marko_siggia(x + dx, p, (x + dx).max() * (1.0 + np.exp(v)), kT)
                    - u[nb]
                    for (x, f), v in zip(branches, u[:nb], strict=True)
                ]
            )

        u0 = np.concatenate([np.full(nb, np.log(0.2)), np.zeros(n_off)])
        d_max = [CONTACT_SHIFT_MAX] if contact else []
        lo = np.concatenate([np.full(nb, -12.0), [-100.0], -np.asarray(d_max)])
        hi = np.concatenate([np.full(nb, 5.0), [100.0], d_max])
        r = least_squares(residuals, u0, bounds=(lo, hi), method="trf")
        at_bound = contact and abs(r.x[-1]) > 0.99 * CONTACT_SHIFT_MAX
        return float(np.sum(r.fun**2)), r.fun.size, at_bound

    def rms(log_p):
        out = [fit_curve(b, float(np.exp(log_p))) for b in by_curve.values()]
        return float(np.sqrt(sum(o[0] for o in out) / sum(o[1] for o in out))), out

    opt = minimize_scalar(
        lambda u: rms(u)[0],
        bounds=(np.log(0.1), np.log(1.0)),
        method="bounded",
        options={"xatol": 0.01},
    )
    value, out = rms(opt.x)
    n_par = 1 + len(samples) + n_off * len(by_curve)
    return value, float(np.exp(opt.x)), n_par, int(sum(o[2] for o in out))


def run(name, curves, speed):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        prepared = sb.afm.prepare_curves(curves)
    print(
        f"\n## {name}: {len(curves)} curves, {prepared.n_skipped} without peaks "
        f"({len(caught)} warnings)\n"
    )
    fits = {}
    for points in ("branches", "curve"):
        t0 = time.perf_counter()
        res = sb.fit_afm(prepared.curves, start=START, speed=speed, points=points, variant="shared")
        fits[points] = (res, time.perf_counter() - t0)
    per_peak = sb.afm.fit_per_peak(prepared.curves, min_points=MIN_POINTS)
    samples = branch_samples(prepared.curves)
    assert sum(x.size for _, x, _ in samples) == int(per_peak.n_points.sum())
    res, t_fit = fits["branches"]
    rms = {p: branch_rms(r, samples)[0] for p, (r, _) in fits.items()}
    # the per-peak fit's own RMS, recomputed on the same samples as a check
    assert np.isclose(
        np.sqrt(np.sum(per_peak.rms**2 * per_peak.n_points) / per_peak.n_points.sum()),
        per_peak.rms_total,
    )
    rms_fixed_b = fixed_b_rms(samples, float(res.params.persistence_length), float(START.kT))
    rms_curve_b, n_curve_b = per_curve_b_rms(samples, float(START.kT))
    rms_off, p_off, n_off, _ = offset_rms(samples, float(START.kT))
    rms_off2, p_off2, n_off2, n_shift_bound = offset_rms(samples, float(START.kT), contact=True)
    report = dict(res.report)
    report.update(
        n_curves=len(curves),
        n_skipped=prepared.n_skipped + res.report["n_skipped"],
        skipped=prepared.skipped + res.report["skipped"],
        seconds_total=t_fit,
        branch_samples=int(per_peak.n_points.sum()),
        branch_rms_global_pN=rms["branches"],
        branch_rms_global_whole_curve_fit_pN=rms["curve"],
        branch_rms_per_peak_pN=per_peak.rms_total,
        branch_rms_fixed_b_pN=rms_fixed_b,
        branch_rms_per_curve_b_pN=rms_curve_b,
        branch_rms_force_offset_pN=rms_off,
        force_offset_persistence_length_nm=p_off,
        branch_rms_force_offset_contact_shift_pN=rms_off2,
        force_offset_contact_shift_persistence_length_nm=p_off2,
        contact_shifts_at_bound=n_shift_bound,
        rms_ratio=rms["branches"] / per_peak.rms_total,
        rms_ratio_whole_curve_fit=rms["curve"] / per_peak.rms_total,
        per_peak_n_params=per_peak.n_params,
        per_peak_persistence_length_median_nm=float(np.median(per_peak.persistence_length)),
        per_peak_persistence_length_quartiles_nm=[
            float(q) for q in np.percentile(per_peak.persistence_length, [25, 75])
        ],
    )
    d = OUT / name
    sb.afm.save_report(report, d)
    stats = sb.afm.rupture_statistics(res)
    sb.afm.plot_overlay(
        res, indices=range(min(4, len(res.names))), path=d / "overlay.png", stats=stats
    )
    print(
        "| parameter | fitted on the branch samples, ± 1σ (the fit's default) | "
        "fitted on the whole curve | unit |\n|---|---|---|---|"
    )
    whole = fits["curve"][0].report
    for row, row_w in zip(report["table"], whole["table"], strict=True):

        def cell(r):
            return f"{r['value']:.4g} ± {r['plus_minus']:.2g}" + (
                " (at bound)" if r["at_bound"] else ""
            )

        print(f"| {row['parameter']} | {cell(row)} | {cell(row_w)} | {UNITS[row['parameter']]} |")
    n_global = report["n_parameters"]
    print(
        f"\n| fit | parameters | RMS on the {report['branch_samples']} branch samples (pN) |\n"
        "|---|---|---|\n"
        f"| global, fitted on the branch samples | {n_global} | {rms['branches']:.2f} |\n"
        f"| global, fitted on the whole curve | {n_global} | {rms['curve']:.2f} |\n"
        f"| per branch, p fixed at the global b, L free | {len(samples) + 1} | "
        f"{rms_fixed_b:.2f} |\n"
        f"| one p per curve (molecule), L free per branch | {n_curve_b} | {rms_curve_b:.2f} |\n"
        f"| one shared p ({p_off:.3g} nm), L free per branch, a force offset per curve | "
        f"{n_off} | {rms_off:.2f} |\n"
        f"| one shared p ({p_off2:.3g} nm), L free, force offset and contact shift per curve "
        f"({n_shift_bound} shifts at ±{CONTACT_SHIFT_MAX:g} nm) | {n_off2} | {rms_off2:.2f} |\n"
        f"| per-peak Marko-Siggia, free (p, L) | {per_peak.n_params} | "
        f"{per_peak.rms_total:.2f} |\n"
    )
    print(
        f"- RMS ratio global / per-peak: {report['rms_ratio']:.3f} (fitted on the branches), "
        f"{report['rms_ratio_whole_curve_fit']:.3f} (fitted on the whole curve); target <= 1.2"
    )
    print(
        f"- RMS ratio with per-curve nuisances / per-peak: {rms_off / per_peak.rms_total:.3f} "
        f"(force offset), {rms_off2 / per_peak.rms_total:.3f} (force offset and contact shift)"
    )
    print(
        f"- per-peak p: median {report['per_peak_persistence_length_median_nm']:.3g} nm, "
        f"quartiles {report['per_peak_persistence_length_quartiles_nm'][0]:.3g}-"
        f"{report['per_peak_persistence_length_quartiles_nm'][1]:.3g} nm"
    )
    for label, rep in (("branch", report), ("whole-curve", whole)):
        print(
            f"- rupture forces ({label} fit), observed vs predicted: KS D = "
            f"{rep['ks_rupture_force'][0]:.3f}, p = {rep['ks_rupture_force'][1]:.3g}; PIT vs "
            f"uniform: D = {rep['ks_pit'][0]:.3f}, p = {rep['ks_pit'][1]:.3g}; {rep['n_peaks']} ruptures"
        )
    print(
        f"- {report['iterations_stage1']} + {report['iterations']} Newton iterations "
        f"({report['result']}); {report['n_available_lengths_at_bound']} L_k at a bound; "
        f"wall time {t_fit:.1f} s (branches fit), {fits['curve'][1]:.1f} s (whole-curve fit)"
    )
    return report


if __name__ == "__main__":
    cnga1 = sb.load_afm(DATA / "CNGA1_104_selected.txt")
    if N is not None:
        cnga1 = cnga1[:N]
    rep = run("cnga1", cnga1, 500.0)
    jpk = [c for p in sorted(DATA.glob("jpk-force-save-*.txt")) for c in sb.load_afm(p)]
    rep_jpk = run("jpk", jpk, 500.0)
    (ROOT / "docs" / "figures").mkdir(parents=True, exist_ok=True)
    shutil.copy(OUT / "cnga1" / "overlay.png", ROOT / "docs" / "figures" / "afm_fit.png")
    print(json.dumps({"cnga1_rms_ratio": rep["rms_ratio"], "jpk_rms_ratio": rep_jpk["rms_ratio"]}))
