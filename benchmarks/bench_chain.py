"""Paper-scale quasistatic chain (issue 3's figures): 100 blocks, D = 25/nm
(50 000 polymers), N = 8, φ = 1, deterministic thresholds, to full detachment.

Prints compile time, run time and polymer-steps/s of the JAX solver; with
--numpy also the plain NumPy/SciPy baseline (benchmarks/numpy_reference.py) on
the same population, and the speed-up; with --seeds K an ensemble of K seeds.

    python benchmarks/bench_chain.py [--numpy] [--seeds 8] [--n-blocks 100] [--density 25]
"""

import argparse
import pathlib
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.simulate import _chunk_jit, _drive, _setup, _to_result  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from numpy_reference import run_reference  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n-blocks", type=int, default=100)
    ap.add_argument("--density", type=float, default=25.0)
    ap.add_argument("--n-bonds", type=int, default=8)
    ap.add_argument("--numpy", action="store_true", help="also time the NumPy baseline")
    ap.add_argument("--seeds", type=int, default=0, help="also time an ensemble of this many seeds")
    args = ap.parse_args(argv)
    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=args.n_blocks, length=20.0 * args.n_blocks),
        population=sb.PopulationParams(density=args.density, n_bonds=args.n_bonds),
    ).resolved()
    key = jax.random.PRNGKey(0)
    n_poly = args.n_blocks * cfg.slots_per_block

    t0 = time.perf_counter()
    tables, state = _setup(key, cfg)
    jax.block_until_ready(state)
    _chunk_jit.lower(state, tables, cfg, n_trials=2000).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    state = _drive(
        state, tables, cfg, lambda s, t: _chunk_jit(s, t, cfg, n_trials=2000), progress=False
    )
    jax.block_until_ready(state)
    t_run = time.perf_counter() - t0
    res = _to_result(state, cfg)
    m = sb.crack_metrics(res)
    trials = int(res.stats["trial_steps"])
    print(
        f"chain: {args.n_blocks} blocks, {n_poly} polymers, N = {args.n_bonds}; result {int(res.result)}"
    )
    print("stats:", {k: int(v) for k, v in res.stats.items()})
    print(
        f"initiation {m['initiation_time']:.4f} s, critical crack {m['critical_length']:.0f} nm, "
        f"stable speed {m['stable_speed'] / 1e3:.1f} um/s, peak F_int {m['peak_f_avg'] * 2000 / 1e6:.2f} uN"
    )
    print(f"compile time: {t_compile:.1f} s (target <= 30 s)")
    print(f"run time:     {t_run:.1f} s (target <= 5 s)")
    print(f"polymer-steps/s (trial steps): {n_poly * trials / t_run:.3e}")
    if args.numpy:
        t0 = time.perf_counter()
        ref = run_reference(cfg, key)
        t_np = time.perf_counter() - t0
        print(
            f"NumPy baseline: {t_np:.1f} s, {ref['trial_steps']} trial steps; JAX speed-up {t_np / t_run:.1f}x "
            "(target >= 10x)"
        )
    if args.seeds:
        keys = jax.random.split(key, args.seeds)
        t0 = time.perf_counter()
        sb.simulate_ensemble(cfg, keys)
        t_ens = time.perf_counter() - t0
        print(
            f"ensemble of {args.seeds}: {t_ens:.1f} s incl. compile = {t_ens / t_run:.1f}x the single run "
            "(target <= 6x)"
        )


if __name__ == "__main__":
    main()
