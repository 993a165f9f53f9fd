"""The model variants on the real curves, and how well each predicts
held-out curves.

For CNGA1 (104 curves, speed assumed 500 nm/s) and the 5 JPK curves: every variant
of `fit_afm` (shared b; a force offset per curve; hierarchical b; both) fitted on the
rising-branch samples, with its residual RMS on exactly the per-peak WLC fits' samples
and the ratio to theirs (target <= 1.2 with fewer parameters than their 2 per peak),
the parameter count, AIC and BIC (`sb.afm.compare_variants`); then the K-fold
cross-validated PIT of the held-out ruptures (K = 5, or the number of curves if
fewer), its KS statistic and p (goal p > 0.01 on CNGA1 for the best variant), and by
tercile of the predicted median force the mean PIT (over- or under-predicted forces).
Writes results/afm_variants/{cnga1,jpk}.json and the overlay with the PIT histogram
of the best variant. `python experiments/afm_variants_real.py [n_cnga1_curves]`.
"""

import json
import pathlib
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)
import sbhl_jax as sb  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / ".." / "shared" / "data" / "afm" / "fodis"
OUT = ROOT / "results" / "afm_variants"
N = int(sys.argv[1]) if len(sys.argv) > 1 else None
START = sb.PolymerParams(formation=False, persistence_length=0.4)


def run(name, curves):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prepared = sb.afm.prepare_curves(curves).curves
    t0 = time.perf_counter()
    table = sb.afm.compare_variants(prepared, start=START, speed=500.0)
    print(f"\n## {name}: {len(prepared)} curves with peaks ({time.perf_counter() - t0:.0f} s)\n")
    print(sb.afm.variant_table_markdown(table["rows"]))
    folds = min(5, len(prepared))
    print(f"\n{folds}-fold cross-validated PIT of the held-out ruptures:\n")
    print(
        "| variant | KS D | KS p | mean PIT by predicted-median tercile (low, mid, high) | b (nm) | spread |"
    )
    print("|---|---|---|---|---|---|")
    cvs = {}
    for v, res in table["fits"].items():
        cv = sb.afm.cross_validate(res, folds)
        cvs[v] = cv
        terc = ", ".join(f"{r['mean_pit']:.2f}" for r in cv["misfit"])
        spread = f"{res.spread:.3f}" if res.spread is not None else "-"
        print(
            f"| {v} | {cv['ks'][0]:.3f} | {cv['ks'][1]:.2g} | {terc} | "
            f"{float(res.params.persistence_length):.3f} | {spread} |"
        )
    best = min(cvs, key=lambda v: cvs[v]["ks"][0])
    print(f"\nbest by CV KS: {best}; its misfit by predicted median force:")
    for r in cvs[best]["misfit"]:
        lo, hi = r["predicted_median_pN"]
        print(
            f"- {lo:.0f}-{hi:.0f} pN ({r['n']}): mean PIT {r['mean_pit']:.2f}, "
            f"{100 * r['below_0.1']:.0f} % < 0.1, {100 * r['above_0.9']:.0f} % > 0.9: {r['reading']}"
        )
    for v, res in table["fits"].items():
        print(
            f"- {v}: Bell correlations {res.report['bell_correlation']}, notes {res.report['notes']}"
        )
    OUT.mkdir(parents=True, exist_ok=True)
    res = table["fits"][best]
    rep = dict(res.report)
    rep["cross_validation"] = {
        "folds": folds,
        "ks_pit": cvs[best]["ks"],
        "pit": [float(u) for u in cvs[best]["pit"]],
        "n_ruptures": int(cvs[best]["pit"].size),
        "misfit": cvs[best]["misfit"],
    }
    import dataclasses

    sb.afm.plot_overlay(dataclasses.replace(res, report=rep), path=OUT / f"{name}_overlay.png")
    summary = {
        "rows": table["rows"],
        "cv": {v: {"ks": c["ks"], "misfit": c["misfit"]} for v, c in cvs.items()},
        "best": best,
    }
    (OUT / f"{name}.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


if __name__ == "__main__":
    cnga1 = sb.load_afm(DATA / "CNGA1_104_selected.txt")
    run("cnga1", cnga1[:N] if N else cnga1)
    jpk = [c for p in sorted(DATA.glob("jpk-force-save-*.txt")) for c in sb.load_afm(p)]
    run("jpk", jpk)
