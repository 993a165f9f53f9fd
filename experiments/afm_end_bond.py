"""What the detachment's likelihood is conditioned on, measured on synthetic curves.

`n_curves` synthetic curves (8 loops each, 10 pN white noise, 10², 10³, 10⁴ nm/s) drawn
with every loop released before the detachment (`sb.afm.synthetic_sawtooth` redraws the
others, as curves with all their loops are what gets selected), fitted twice with the
shared variant: the end bond's survival counted from the last loop on (`end_bond=
"after_loops"`, the default) and over the whole curve (`"whole_curve"`). Prints each
parameter's error (fitted/true - 1) and σ(log) by the sandwich.
`python experiments/afm_end_bond.py [n_curves]` (default 2000; about 100 s a fit).
"""

import sys
import time
import warnings

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from afm_speeds import NAMES, TRUE, print_recovery  # noqa: E402  (experiments/, beside it)

import sbhl_jax as sb  # noqa: E402

if __name__ == "__main__":
    N = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    truth = np.log([float(getattr(TRUE, n)) for n in NAMES])
    curves, peaks, info = sb.afm.synthetic_sawtooth(
        jax.random.PRNGKey(51), N, TRUE, speeds=(1e2, 1e3, 1e4), n_bonds=8, noise=10.0,
        extent=260.0,
    )  # fmt: skip
    print(f"{N} curves, {sum(len(p) for p in peaks)} ruptures; {info['redrawn']} draws redrawn")
    rows = {}
    for end_bond in ("after_loops", "whole_curve"):
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = sb.fit_afm(
                curves, peaks, start=TRUE, noise=10.0, variant="shared", end_bond=end_bond
            )
        rows[end_bond] = (res, time.perf_counter() - t0)
    print("\nerror (fitted/true - 1) and σ(log), sandwich\n")
    print_recovery(rows, truth)
    print("| seconds | " + " | ".join(f"{t:.0f}" for _, t in rows.values()) + " |")
