"""The rate laws on the real curves: Bell's against Dudko-Hummer-Szabo's (ν = 1/2, 2/3),
each with one α0 for all curves and with α0 heterogeneous across curves.

For the CNGA1 curves (speed assumed 500 nm/s) and the 5 JPK curves, the default variant
(b per curve about a log-normal population, a force offset per curve) fitted under each
law, without and with `heterogeneity=("alpha0",)` (α0_c log-normal about a fitted median
with a fitted spread s; the held-out PIT integrates over that population): the fitted
globals, the residual RMS on the per-peak WLC fits' samples as a ratio to theirs, the
parameter count, AIC and BIC (every α0_c counted as a parameter), and the 5-fold
cross-validated PIT of the held-out ruptures, its KS p (goal p > 0.01 on CNGA1), the
mean PIT by tercile of the predicted median force (0.5 each where the model is
calibrated) and the PIT histogram in tenths (0.1 each; a hump: the predicted spread too
wide). `python experiments/afm_kinetics_real.py [cnga1|jpk] [n_curves]`; writes
results/afm_kinetics/{cnga1,jpk}.json.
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
OUT = ROOT / "results" / "afm_kinetics"
DATASET = sys.argv[1] if len(sys.argv) > 1 else "cnga1"
N = int(sys.argv[2]) if len(sys.argv) > 2 else None
LAWS = {
    "bell": sb.PolymerParams(formation=False, persistence_length=0.4),
    "dhs 1/2": sb.PolymerParams(formation=False, persistence_length=0.4, kinetics="dhs", nu=0.5),
    "dhs 2/3": sb.PolymerParams(
        formation=False, persistence_length=0.4, kinetics="dhs", nu=2.0 / 3.0
    ),
}
HETEROGENEITY = {"": (), " + α0 spread": ("alpha0",)}


def load(dataset):
    if dataset == "cnga1":
        return sb.load_afm(DATA / "CNGA1_104_selected.txt")
    if dataset == "jpk":
        return [c for p in sorted(DATA.glob("jpk-force-save-*.txt")) for c in sb.load_afm(p)]
    raise SystemExit(f"dataset must be cnga1 or jpk, got {dataset!r}")


def main():
    curves = load(DATASET)
    curves = curves[:N] if N else curves
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prepared = sb.afm.prepare_curves(curves).curves
    folds = min(5, len(prepared))
    samples = sb.afm.variants.branch_samples(prepared)
    per_peak = sb.afm.fit_per_peak(prepared)
    print(f"{DATASET}: {len(prepared)} curves with peaks, {folds}-fold cross-validation\n")
    print("| model | b (nm) | α0 (1/s) | s of log α0 | Δx_f (nm) | ΔG_f (kT) | ΔG_e (kT) | RMS ratio "
          "| parameters | AIC | BIC | CV KS p | mean PIT by predicted-median tercile | PIT tenths "
          "| converged | s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = {}
    for law, start in LAWS.items():
        for label, het in HETEROGENEITY.items():
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = sb.fit_afm(
                    prepared, start=start, speed=500.0, cv_folds=folds, heterogeneity=het
                )
            rep, p = res.report, res.params
            cv = rep.get("cross_validation") or {}
            terc = [r["mean_pit"] for r in cv.get("misfit", [])]
            dhs = p.kinetics == "dhs"
            s_a = (res.spreads or {}).get("alpha0")
            name = law + label
            ratio = sb.afm.variants.branch_rms(res, samples) / per_peak.rms_total
            rows[name] = {
                **{n: float(getattr(p, n)) for n in res.uncertainty},
                "alpha0_spread_log": s_a,
                "plus_minus": {n: u["plus_minus"] for n, u in res.uncertainty.items()},
                "rms_ratio": ratio,
                "n_parameters": rep["n_parameters"],
                "aic": rep["aic"],
                "bic": rep["bic"],
                "cv_ks": cv.get("ks_pit"),
                "cv_misfit": cv.get("misfit"),
                "cv_pit_histogram": cv.get("pit_histogram"),
                "converged": rep["converged"],
                "seconds": time.perf_counter() - t0,
            }
            print(
                f"| {name} | {float(p.persistence_length):.3f} | {float(p.alpha0):.3g} | "
                f"{f'{s_a:.2f}' if s_a is not None else '-'} | {float(p.dx_break):.3f} | "
                f"{f'{float(p.barrier_break):.1f}' if dhs else '-'} | "
                f"{f'{float(p.barrier_end):.1f}' if dhs else '-'} | {ratio:.3f} | "
                f"{rep['n_parameters']} | {rep['aic']:.1f} | "
                f"{rep['bic']:.1f} | {cv['ks_pit'][1]:.2g} | "
                f"{', '.join(f'{t:.2f}' for t in terc)} | "
                f"{' '.join(f'{t:.2f}' for t in cv['pit_histogram'])} | {rep['converged']} | "
                f"{rows[name]['seconds']:.0f} |",
                flush=True,
            )
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{DATASET}.json").write_text(json.dumps(rows, indent=2, default=float))


if __name__ == "__main__":
    main()
