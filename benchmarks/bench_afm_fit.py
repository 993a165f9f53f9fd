"""Benchmark: the global fit of all 104 CNGA1 curves (target: at most 2 minutes on 2 cores).

Prints the seconds of preprocessing, of the first fit (compilation included) and
of a second fit of the same curves (compiled), each split into its two optimiser
stages and the report (covariance, rupture statistics); compilation is estimated as
first minus second call; and the fitted b with its ±.
`python benchmarks/bench_afm_fit.py [variant]` (default: the default variant,
hierarchical+offset).
"""

import pathlib
import sys
import time
import warnings

import jax

jax.config.update("jax_enable_x64", True)
import sbhl_jax as sb  # noqa: E402

DATA = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "afm" / "fodis"

t0 = time.perf_counter()
curves = sb.load_afm(DATA / "CNGA1_104_selected.txt")
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    prepared = sb.afm.prepare_curves(curves)
t1 = time.perf_counter()
start = sb.PolymerParams(formation=False, persistence_length=0.4)
variant = sys.argv[1] if len(sys.argv) > 1 else sb.afm.fit.DEFAULT_VARIANT
res = sb.fit_afm(prepared.curves, start=start, speed=500.0, variant=variant)
t2 = time.perf_counter()
first = res.report
res = sb.fit_afm(prepared.curves, start=start, speed=500.0, variant=variant)
t3 = time.perf_counter()


def split(rep, total):
    s1, s2 = rep.get("seconds_stage", [float("nan")] * 2)
    return (
        f"stage 1 (setup + b, L_k) {s1:.1f} s, stage 2 (all) {s2:.1f} s, "
        f"report {total - rep['seconds_fit']:.1f} s"
    )


b = res.uncertainty["persistence_length"]
print(
    f"variant {variant}: b = {float(res.params.persistence_length):.3g} ± {b['plus_minus']:.2g} nm, "
    f"σ(ln b) = {b['std_log']:.3g} ({res.uncertainty_method})"
)
print(f"load + preprocess {len(curves)} curves: {t1 - t0:.1f} s")
print(
    f"fit (first call, with compilation): {t2 - t1:.1f} s; iterations "
    f"{res.report['iterations_stage1']} + {res.report['iterations']}, "
    f"{res.report.get('hessian_evaluations')} Hessian evaluations; {split(first, t2 - t1)}"
)
print(f"fit (second call, compiled): {t3 - t2:.1f} s; {split(res.report, t3 - t2)}")
print(f"compilation (first minus second call): {t2 - t1 - (t3 - t2):.1f} s")
print(f"target 120 s: {'met' if t2 - t1 <= 120 else 'MISSED'} (first call)")
