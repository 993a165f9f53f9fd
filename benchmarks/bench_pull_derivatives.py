"""Cost of the pull's derivatives: a bundle of 10^5 polymers (N = 8, mixed precision,
10^3 nm/s to full detachment), the plain pull against `jax.jacfwd` with respect to 1 and
to 5 polymer parameters (b, α0, Δx_f, α_e, Δx_e) of the sum of rupture forces and the
dissipated energy.

Prints each program's compile time (first call) and the median of `--repeat` runs, and
each Jacobian's time as a multiple of the plain pull timed in the same process. The
Jacobian's pass computes the plain run (its values are returned bit for bit) and then
the run carrying the tangents.

    python benchmarks/bench_pull_derivatives.py [--n-polymers 100000] [--tangents 1,5]
                                                [--repeat 3]
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402

NAMES = ("persistence_length", "alpha0", "dx_break", "alpha_end", "dx_end")


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n-polymers", type=int, default=100_000)
    ap.add_argument("--n-bonds", type=int, default=8)
    ap.add_argument("--tangents", default="1,5", help="parameter counts, comma-separated (1-5)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    pop = sb.sample_population(jax.random.PRNGKey(0), args.n_polymers, args.n_bonds)
    x_max = 1.05 * float(pop.contour_length.max())
    solver = sb.SolverParams(max_steps=200_000, max_trials=1_000_000, precision="mixed")
    base = sb.PolymerParams()
    x0 = jnp.array([float(getattr(base, n)) for n in NAMES])

    def observed(x, pop, k):
        """(sum of rupture forces, dissipated energy) with the first k of NAMES from x."""
        fields = {n: (x[i] if i < k else getattr(base, n)) for i, n in enumerate(NAMES)}
        res = sb.pull(pop, sb.PolymerParams(**fields), 1e3, x_max, solver=solver)
        force = res.events.force
        return jnp.stack([jnp.where(jnp.isfinite(force), force, 0.0).sum(), res.dissipated[-1]])

    programs = [("plain pull", jax.jit(lambda x, pop: observed(x, pop, 0)))]
    for k in (int(s) for s in args.tangents.split(",")):

        def jac(x, pop, k=k):
            return jax.jacfwd(lambda y: observed(jnp.concatenate([y, x[k:]]), pop, k))(x[:k])

        programs.append((f"jacfwd, {k} parameter{'s' if k > 1 else ''}", jax.jit(jac)))

    print(f"devices: {jax.devices()}")
    print(f"bundle: {args.n_polymers} polymers, N = {args.n_bonds}, mixed precision, 1e3 nm/s")
    plain = None
    for name, fn in programs:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x0, pop))
        t_first = time.perf_counter() - t0
        runs = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(x0, pop))
            runs.append(time.perf_counter() - t0)
        t = float(np.median(runs))
        plain = t if plain is None else plain
        print(
            f"{name}: first call {t_first:.1f} s, run {t:.2f} s (median of {args.repeat}), "
            f"{t / plain:.1f}x the plain pull"
        )


if __name__ == "__main__":
    main()
