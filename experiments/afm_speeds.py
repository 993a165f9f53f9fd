"""Curves at several pulling speeds in one fit separate the Bell rate from the distance.

The same synthetic curves (N = 8 loops each, 10 pN white noise, drawn from the fit's
model: `sb.afm.synthetic_sawtooth`) at one speed (10³ nm/s) and at three speeds a
decade apart (10², 10³, 10⁴ nm/s, each curve fitted at its own speed). Prints, per
parameter, the relative error, σ(log) (sandwich) and the correlation of (α0, Δx_f)
and (α_e, Δx_e). `python experiments/afm_speeds.py [n_curves]` (default 400).
"""

import sys
import time
import warnings

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
import sbhl_jax as sb  # noqa: E402
from sbhl_jax.afm.problem import GLOBAL_NAMES as NAMES  # noqa: E402

TRUE = sb.PolymerParams(formation=False)


def print_recovery(rows, truth):
    """Markdown rows of each global's error (fitted/true - 1) and σ(log) by the sandwich,
    one column per fit of `rows` ({label: (AFMFitResult, seconds)}); `truth`: the true
    log values, in the order of NAMES."""
    print("| parameter | " + " | ".join(rows) + " |\n|---|" + "---|" * len(rows))
    for i, n in enumerate(NAMES):
        cells = []
        for res, _ in rows.values():
            s = np.sqrt(res.covariances["sandwich"][i, i])
            cells.append(f"{np.exp(res.theta_g[i] - truth[i]) - 1:+.3f} (σ {s:.3f})")
        print(f"| {n} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    N = int(sys.argv[1]) if len(sys.argv) > 1 else 400
    truth = np.log([float(getattr(TRUE, n)) for n in NAMES])
    rows = {}
    for label, speeds in (("one speed (10³ nm/s)", (1e3,)), ("three speeds", (1e2, 1e3, 1e4))):
        t0 = time.perf_counter()
        curves, peaks, _ = sb.afm.synthetic_sawtooth(
            jax.random.PRNGKey(51), N, TRUE, speeds=speeds, n_bonds=8, noise=10.0, extent=260.0
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = sb.fit_afm(curves, peaks, start=TRUE, noise=10.0, variant="shared")
        rows[label] = (res, time.perf_counter() - t0)
    print(
        f"\n{N} curves, {sum(len(p) for p in peaks)} ruptures; error (fitted/true - 1) and σ(log), sandwich\n"
    )
    print_recovery(rows, truth)
    for pair in ("alpha0/dx_break", "alpha_end/dx_end"):
        print(
            f"| corr {pair} | "
            + " | ".join(f"{r.report['bell_correlation'][pair]:+.3f}" for r, _ in rows.values())
            + " |"
        )
    print("| seconds | " + " | ".join(f"{t:.0f}" for _, t in rows.values()) + " |")
