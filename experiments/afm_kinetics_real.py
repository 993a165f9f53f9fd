"""The rate laws on the real curves: Bell's against Dudko-Hummer-Szabo's (ν = 1/2, 2/3).

For the CNGA1 curves (speed assumed 500 nm/s), the default variant (b per curve about
a log-normal population, a force offset per curve) fitted under each law: the fitted
globals, AIC and BIC (the DHS fits carry the two barriers more), and the 5-fold
cross-validated PIT of the held-out ruptures, its KS p (goal p > 0.01) and the mean
PIT by observed-force tercile (0.5 each where the law predicts the spread of the
rupture forces). `python experiments/afm_kinetics_real.py [n_curves]`; writes
results/afm_kinetics/cnga1.json.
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
N = int(sys.argv[1]) if len(sys.argv) > 1 else None
LAWS = {
    "bell": sb.PolymerParams(formation=False, persistence_length=0.4),
    "dhs 1/2": sb.PolymerParams(formation=False, persistence_length=0.4, kinetics="dhs", nu=0.5),
    "dhs 2/3": sb.PolymerParams(
        formation=False, persistence_length=0.4, kinetics="dhs", nu=2.0 / 3.0
    ),
}


def main():
    curves = sb.load_afm(DATA / "CNGA1_104_selected.txt")
    curves = curves[:N] if N else curves
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prepared = sb.afm.prepare_curves(curves).curves
    print(f"CNGA1: {len(prepared)} curves with peaks\n")
    print("| law | b (nm) | α0 (1/s) | Δx_f (nm) | ΔG_f (kT) | ΔG_e (kT) | AIC | BIC "
          "| CV KS p | mean PIT by force tercile | converged | s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = {}
    for law, start in LAWS.items():
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = sb.fit_afm(prepared, start=start, speed=500.0, cv_folds=5)
        rep, p = res.report, res.params
        cv = rep.get("cross_validation") or {}
        terc = [r["mean_pit"] for r in cv.get("misfit", [])]
        dhs = p.kinetics == "dhs"
        rows[law] = {
            **{n: float(getattr(p, n)) for n in res.uncertainty},
            "plus_minus": {n: u["plus_minus"] for n, u in res.uncertainty.items()},
            "aic": rep["aic"],
            "bic": rep["bic"],
            "cv_ks": cv.get("ks_pit"),
            "cv_misfit": cv.get("misfit"),
            "converged": rep["converged"],
            "seconds": time.perf_counter() - t0,
        }
        print(
            f"| {law} | {float(p.persistence_length):.3f} | {float(p.alpha0):.3g} | "
            f"{float(p.dx_break):.3f} | {f'{float(p.barrier_break):.1f}' if dhs else '-'} | "
            f"{f'{float(p.barrier_end):.1f}' if dhs else '-'} | {rep['aic']:.1f} | "
            f"{rep['bic']:.1f} | {cv['ks_pit'][1]:.2g} | "
            f"{', '.join(f'{t:.2f}' for t in terc)} | {rep['converged']} | "
            f"{rows[law]['seconds']:.0f} |",
            flush=True,
        )
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "cnga1.json").write_text(json.dumps(rows, indent=2, default=float))


if __name__ == "__main__":
    main()
