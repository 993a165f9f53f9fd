"""Item 6: the global fit of the polymer model to the 104 CNGA1 curves and the 5 JPK curves.

Compares with the standard per-peak Marko-Siggia fit (`sb.afm.fit_per_peak`,
scipy curve_fit, 2 parameters per peak) on the same samples (the rising
branches), and the predicted rupture-force distribution with the observed one
(KS). Writes results/afm_fit/{cnga1,jpk}/report.{json,md}, overlay PNGs, and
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


def branch_rms(res, prepared):
    """RMS (pN) of data minus the global model on the per-peak fit's branch samples."""
    by_name = {n: i for i, n in enumerate(res.names)}
    sq, n = 0.0, 0
    for pc in prepared:
        i = by_name[pc.name]
        for j in range(len(pc.peaks)):
            x, f = pc.branch(j)
            keep = x > 0.0
            if keep.sum() < 5:
                continue
            m = res.model_force(i, x[keep])
            sq += float(np.sum((m - f[keep]) ** 2))
            n += int(keep.sum())
    return float(np.sqrt(sq / n))


def run(name, curves, speed):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        prepared = sb.afm.prepare_curves(curves)
    print(
        f"{name}: {len(curves)} curves, {prepared.n_skipped} without peaks ({len(caught)} warnings)"
    )
    t0 = time.perf_counter()
    res = sb.fit_afm(prepared.curves, start=START, speed=speed)
    t_fit = time.perf_counter() - t0
    per_peak = sb.afm.fit_per_peak(prepared.curves)
    rms_global = branch_rms(res, prepared.curves)
    report = dict(res.report)
    report.update(
        n_curves=len(curves),
        n_skipped=prepared.n_skipped + res.report["n_skipped"],
        skipped=prepared.skipped + res.report["skipped"],
        seconds_total=t_fit,
        branch_rms_global_pN=rms_global,
        branch_rms_per_peak_pN=per_peak.rms_total,
        rms_ratio=rms_global / per_peak.rms_total,
        per_peak_n_params=per_peak.n_params,
        per_peak_persistence_length_median_nm=float(np.median(per_peak.persistence_length)),
    )
    d = OUT / name
    sb.afm.save_report(report, d)
    stats = sb.afm.rupture_statistics(res)
    sb.afm.plot_overlay(
        res, indices=range(min(4, len(res.names))), path=d / "overlay.png", stats=stats
    )
    print(sb.afm.report_markdown(report))
    print(
        f"- branch RMS: global {rms_global:.2f} pN with {report['n_parameters']} parameters; "
        f"per-peak Marko-Siggia {per_peak.rms_total:.2f} pN with {per_peak.n_params}: "
        f"ratio {report['rms_ratio']:.3f} (target <= 1.2)"
    )
    print(f"- wall time {t_fit:.1f} s")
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
