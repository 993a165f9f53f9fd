"""Do the fit's 68 % intervals cover the truth on curves it does not model exactly?

Replicate data sets of synthetic sawtooth curves (`sb.afm.synthetic_sawtooth`) with
correlated noise (AR(1), ρ = 0.9 at 0.5 nm spacing) and model error (each curve's own
persistence length, log-normal with spread 0.1 about b), fitted with one shared b
(variant "shared"). For each parameter and each covariance method, the fraction
of replicates whose nominal 68 % interval (log θ ± 1 σ) holds the true value (b: the
population median). Prints the table. `python experiments/afm_coverage.py [replicates]
[curves] [bootstrap resamples]` (default 100 12 0; bootstrap resamples > 0 adds its column).
"""

import sys
import time
import warnings

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
import sbhl_jax as sb  # noqa: E402

NAMES = ("persistence_length", "alpha0", "dx_break", "alpha_end", "dx_end")
TRUE = sb.PolymerParams(formation=False)
RHO, SPREAD, NOISE = 0.9, 0.1, 10.0


def replicate(r, n_curves, n_boot, speeds=(1e2, 1e3, 1e4)):
    """Per method, a bool [5]: does its 68 % interval cover the truth? And the fit's log θ."""
    curves, peaks, _ = sb.afm.synthetic_sawtooth(
        jax.random.PRNGKey(1000 + r), n_curves, TRUE, speeds=speeds, noise=NOISE,
        noise_correlation=RHO, persistence_spread=SPREAD, extent=260.0,
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = sb.fit_afm(
            curves, peaks, start=TRUE, noise=NOISE, variant="shared", uncertainty="bootstrap" if n_boot else "sandwich",
            n_bootstrap=max(n_boot, 2), seed=r,
        )  # fmt: skip
    truth = np.log([float(getattr(TRUE, n)) for n in NAMES])
    err = np.asarray(res.theta_g) - truth
    out, se = {}, {}
    for m, cov in res.covariances.items():
        se[m] = np.sqrt(np.diag(cov))
        out[m] = np.abs(err) <= se[m]
    return out, err, se


def coverage_table(n_rep, n_curves, n_boot=0, speeds=(1e2, 1e3, 1e4), verbose=True):
    """{method: coverage [5]} over n_rep replicates, and the errors [n_rep, 5]."""
    hits, errs, ses, t0 = {}, [], {}, time.perf_counter()
    for r in range(n_rep):
        out, err, se = replicate(r, n_curves, n_boot, speeds)
        for m, h in out.items():
            hits.setdefault(m, []).append(h)
            ses.setdefault(m, []).append(se[m])
        errs.append(err)
        if verbose and (r + 1) % 10 == 0:
            print(f"  {r + 1}/{n_rep} replicates, {time.perf_counter() - t0:.0f} s", flush=True)
    cov = {m: np.mean(h, axis=0) for m, h in hits.items()}
    return cov, np.asarray(errs), {m: np.median(s, axis=0) for m, s in ses.items()}


if __name__ == "__main__":
    n_rep = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    n_curves = int(sys.argv[2]) if len(sys.argv) > 2 else 12
    n_boot = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    t0 = time.perf_counter()
    cov, errs, ses = coverage_table(n_rep, n_curves, n_boot)
    print(
        f"\n{n_rep} replicates of {n_curves} curves (3 speeds, AR(1) noise ρ = {RHO}, σ = {NOISE} pN, "
        f"per-curve b spread {SPREAD} in log), shared-b fit; coverage of nominal 68 % intervals:\n"
    )
    methods = [
        m for m in ("sandwich", "sandwich_cr2", "sandwich_cr1", "bootstrap", "hessian") if m in cov
    ]
    print("| parameter | " + " | ".join(methods) + " | mean, sd of log error |")
    print("|---|" + "---|" * (len(methods) + 1))
    for i, n in enumerate(NAMES):
        print(
            f"| {n} | "
            + " | ".join(f"{cov[m][i]:.2f}" for m in methods)
            + f" | {errs[:, i].mean():+.3f}, {errs[:, i].std():.3f} |"
        )
    print("| all (pooled) | " + " | ".join(f"{cov[m].mean():.2f}" for m in methods) + " | |")
    print("\nmedian σ of log θ by method, against the empirical sd of the log error:\n")
    print("| parameter | " + " | ".join(methods) + " | empirical |")
    print("|---|" + "---|" * (len(methods) + 1))
    for i, n in enumerate(NAMES):
        print(
            f"| {n} | "
            + " | ".join(f"{ses[m][i]:.3f}" for m in methods)
            + f" | {errs[:, i].std():.3f} |"
        )
    print(f"\n{time.perf_counter() - t0:.0f} s")
