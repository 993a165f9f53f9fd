"""Cost of a chain run's derivatives: the paper's Fig. 6 chain (`ChainConfig()`, seed 0),
one plain run (`sb.simulate`) against `sb.sensitivity` with respect to 1 and to 5
parameters (lc_max, v_0, Δx_e, b, α_e), the metrics of the elasticity table.

Prints each call's first time (compiling) and the median of `--repeat` runs, each
sensitivity as a multiple of the plain run timed in the same process. A sensitivity run
is one program per chunk that computes the run and carries the tangents beside it.

    python benchmarks/bench_chain_sensitivity.py [--tangents 1,5] [--repeat 3] [--blocks 100]
"""

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.study.derivatives import TIMING_PATHS  # noqa: E402


def timed(fn, repeat):
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return first, float(np.median(runs))


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--tangents", default="1,5", help="parameter counts, comma-separated (1-5)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--blocks", type=int, default=100, help="chain blocks (100: the paper's)")
    args = ap.parse_args(argv)
    config = sb.ChainConfig(fibril=sb.FibrilParams(n_blocks=args.blocks, length=20.0 * args.blocks))
    key = jax.random.PRNGKey(0)
    print(f"devices: {jax.devices()}; chain of {args.blocks} blocks, the paper's Fig. 6 case")
    first, plain = timed(lambda: sb.simulate(config, key), args.repeat)
    print(f"plain run: first call {first:.1f} s, run {plain:.2f} s (median of {args.repeat})")
    for k in (int(s) for s in args.tangents.split(",")):
        first, t = timed(
            lambda k=k: sb.sensitivity(
                config, key, wrt=TIMING_PATHS[:k], metrics=("initiation_time",)
            ),
            args.repeat,
        )
        print(
            f"sensitivity, {k} parameter{'s' if k > 1 else ''}: first call {first:.1f} s, "
            f"run {t:.2f} s (median of {args.repeat}), {t / plain:.1f}x the plain run"
        )


if __name__ == "__main__":
    main()
