"""Recover b, α0, Δx_f, α_e, Δx_e from 50 synthetic AFM curves (start 2x off).

Curves: one polymer each (N = 4 loops, Lc ~ U(75, 225) nm), stochastic
thresholds, formation off, pulled at 10², 10³, 10⁴ nm/s in turn, 10 pN noise on
a 0.5 nm grid. The fit assumes every loop opens before the detachment, so it is
given the curves that show all N loops (as a selection of complete unfolding
patterns does); the fits of all 50, the early detachments included, follow for
comparison. Targets: b within 5 %, each Δx within 10 %, log10 of each rate within
0.3. Prints the errors; about 1 minute on 2 cores.
"""

import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
import sbhl_jax as sb  # noqa: E402

N_CURVES = int(sys.argv[1]) if len(sys.argv) > 1 else 50
TRUE = sb.PolymerParams(formation=False)
START = sb.PolymerParams(
    formation=False, persistence_length=0.2, alpha0=0.15, dx_break=0.5, alpha_end=0.2, dx_end=0.075
)

N_BONDS = 4  # synthetic_curves' default

t0 = time.perf_counter()
curves, peaks, info = sb.afm.synthetic_curves(jax.random.PRNGKey(0), N_CURVES, TRUE)
t1 = time.perf_counter()
complete = [i for i, p in enumerate(peaks) if len(p) == N_BONDS + 1]
res = sb.fit_afm(
    [curves[i] for i in complete], [peaks[i] for i in complete], start=START, noise=10.0,
    variant="shared",
)  # fmt: skip  # one b drew them
t2 = time.perf_counter()
print(
    f"{N_CURVES} curves ({sum(len(p) for p in peaks)} peaks, {info['early_detachment']} "
    f"with the end bond before the last loop), drawn in {t1 - t0:.1f} s; the "
    f"{len(complete)} that show all {N_BONDS} loops fitted in {t2 - t1:.1f} s"
)
print(sb.afm.report_markdown(res.report))
print("\n| parameter | true | fitted | error | target | met |\n|---|---|---|---|---|---|")
for name, kind in [
    ("persistence_length", "rel5"),
    ("alpha0", "log"),
    ("dx_break", "rel10"),
    ("alpha_end", "log"),
    ("dx_end", "rel10"),
]:
    t, f = float(getattr(TRUE, name)), float(getattr(res.params, name))
    if kind == "log":
        err, tgt, s = abs(np.log10(f / t)), 0.3, "log10"
    else:
        err, tgt, s = abs(f / t - 1.0), 0.05 if kind == "rel5" else 0.10, "rel"
    print(
        f"| {name} | {t:.4g} | {f:.4g} ± {res.uncertainty[name]['plus_minus']:.2g} | "
        f"{err:.3g} ({s}) | {tgt} | {'yes' if err <= tgt else 'NO'} |"
    )
print(f"\nall {N_CURVES} curves, the {info['early_detachment']} early detachments included:")
for end_bond in ("after_loops", "whole_curve"):
    r = sb.fit_afm(curves, peaks, start=START, noise=10.0, variant="shared", end_bond=end_bond)
    print(
        f"- end_bond={end_bond!r}: "
        + ", ".join(
            f"{n} {float(getattr(r.params, n)):.4g} ± {r.uncertainty[n]['plus_minus']:.2g}"
            for n in ("alpha0", "dx_break", "alpha_end", "dx_end")
        )
    )
