"""Cost of a chain run's derivatives: the paper's Fig. 6 chain (`ChainConfig()`, seed 0),
one plain run (`sb.simulate`) against `sb.sensitivity` of the initiation time (the
elasticity table's metric: the edge block's polymers carry the tangents) with respect to 1
and to 5 parameters (lc_max, v_0, Δx_e, b, α_e), and to the most of those with every
polymer's tangents carried through the whole run (`full_tangents=True`, as the stable
speed or the dissipated energy need them).

Prints each call's first time (compiling), then `--repeat` rounds of one plain run and
one sensitivity run per parameter count, alternately, so that the host's drift (the same
plain run takes 1.8-4.1 s on a shared machine) hits both alike: the medians, and each
sensitivity as the median of its rounds' multiples of the plain run of the same round.
A sensitivity run is one program per chunk that computes the run and carries the
tangents beside it.

    python benchmarks/bench_chain_sensitivity.py [--tangents 1,5] [--repeat 3] [--blocks 100]
"""

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.study.derivatives import TIMING_PATHS  # noqa: E402


def once(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--tangents", default="1,5", help="parameter counts, comma-separated (1-5)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--blocks", type=int, default=100, help="chain blocks (100: the paper's)")
    ap.add_argument(
        "--no-whole-run",
        action="store_true",
        help="skip the sensitivity that carries the tangents through the whole run",
    )
    args = ap.parse_args(argv)
    config = sb.ChainConfig(fibril=sb.FibrilParams(n_blocks=args.blocks, length=20.0 * args.blocks))
    key = jax.random.PRNGKey(0)
    print(f"devices: {jax.devices()}; chain of {args.blocks} blocks, the paper's Fig. 6 case")
    runs = {"plain": lambda: sb.simulate(config, key)}
    try:
        counts = [int(c) for c in args.tangents.split(",")]
    except ValueError:
        ap.error(f"--tangents: comma-separated integers, got {args.tangents!r}")
    if not all(1 <= k <= len(TIMING_PATHS) for k in counts) or args.repeat < 1:
        ap.error(f"--tangents: counts from 1 to {len(TIMING_PATHS)}; --repeat: at least 1")
    for k in counts:
        runs[k] = lambda k=k: sb.sensitivity(
            config, key, wrt=TIMING_PATHS[:k], metrics=("initiation_time",)
        )
    if not args.no_whole_run:  # the tangents through the whole run, as a later metric needs
        k = max(counts)
        runs["whole"] = lambda: sb.sensitivity(
            config, key, wrt=TIMING_PATHS[:k], metrics=("initiation_time",), full_tangents=True
        )
    first = {name: once(fn) for name, fn in runs.items()}  # compiling
    walls = {name: [] for name in runs}
    for _ in range(args.repeat):  # alternately: a round's runs see the same host
        for name, fn in runs.items():
            walls[name].append(once(fn))
    plain = float(np.median(walls["plain"]))
    print(
        f"plain run: first call {first['plain']:.1f} s, run {plain:.2f} s (median of "
        f"{args.repeat}: {', '.join(f'{w:.2f}' for w in walls['plain'])})"
    )
    for k in [*counts, *(["whole"] if "whole" in runs else [])]:
        ratios = np.array(walls[k]) / np.array(walls["plain"])
        what = (
            f"{k} parameter{'s' if k > 1 else ''}"
            if k != "whole"
            else f"{max(counts)} parameters, tangents through the whole run"
        )
        print(
            f"sensitivity, {what}: first call {first[k]:.1f} s, "
            f"run {float(np.median(walls[k])):.2f} s (median of {args.repeat}: "
            f"{', '.join(f'{w:.2f}' for w in walls[k])}), {float(np.median(ratios)):.1f}x the "
            f"plain run of the same round (rounds: {', '.join(f'{r:.1f}' for r in ratios)})"
        )


if __name__ == "__main__":
    main()
