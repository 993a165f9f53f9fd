"""The 4 µm chain (the Fig. 6 case at 200 blocks of 20 nm) against the paper-scale run
(100 blocks), default settings, seed 0. At 200 blocks the interface force reaches the
mineralized fibril's yield force before the crack starts: the run switches to the
dynamic solver, whose yielded springs slip tooth after tooth; each slip is followed by
Newmark steps for `relax_transits` transit times, the chain between slips by equilibrium
steps. Prints each run's median wall time (compiled; `--repeats`), the ratio, and where
the long run's time goes: the quasistatic phase, the dynamic phase, its Newmark and
equilibrium steps and the cost of a step.

    python benchmarks/bench_long_chain.py [--repeats 3] [--relax-transits 2]
"""

import argparse
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.runs import programs  # noqa: E402
from sbhl_jax.runs.driver import Phase, drive, dynamic_done, quasistatic_done  # noqa: E402


def phases(cfg, key):
    """(quasistatic wall s, dynamic wall s, final dynamic state) of one compiled run."""
    tables, state = programs.setup(key, cfg)
    t0 = time.perf_counter()
    qs = Phase(
        chunk=lambda s: programs.quasistatic_chunk(s, tables, cfg, n_trials=2000),
        done=lambda s: quasistatic_done(s, cfg),
    )
    state = jax.block_until_ready(drive(qs, state))
    t_qs = time.perf_counter() - t0
    dyn = programs.start_dynamic(state, tables, cfg)
    t0 = time.perf_counter()
    dynamic = Phase(
        chunk=lambda s: programs.dynamic_chunk(s, tables, cfg, n_trials=2000),
        done=dynamic_done,
    )
    dyn = jax.block_until_ready(drive(dynamic, dyn))
    return t_qs, time.perf_counter() - t0, dyn


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--relax-transits", type=float, default=2.0)
    args = ap.parse_args(argv)
    key = jax.random.PRNGKey(0)
    short = sb.ChainConfig()
    long = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=200, length=4000.0),
        dynamic=sb.DynamicParams(relax_transits=args.relax_transits),
    )
    for cfg in (short, long):  # compile, uncounted
        sb.simulate(cfg, key)
    walls = {"100": [], "200": []}
    for _ in range(args.repeats):  # alternately, so that drift hits both alike
        for name, cfg in (("100", short), ("200", long)):
            t0 = time.perf_counter()
            res = sb.simulate(cfg, key)
            walls[name].append(time.perf_counter() - t0)
    m100, m200 = (statistics.median(walls[k]) for k in ("100", "200"))
    k = int(res.n_outputs)
    print(f"100 blocks: {m100:.2f} s (runs {', '.join(f'{w:.2f}' for w in walls['100'])})")
    print(
        f"200 blocks: {m200:.2f} s (runs {', '.join(f'{w:.2f}' for w in walls['200'])}), "
        f"{m200 / m100:.1f}x the 100-block run (target <= 4x); ending "
        f"{sb.ENDINGS(int(res.ending)).name} at t = {float(res.time[k - 1]):.4f} s, crack "
        f"{float(res.crack_length[k - 1]):.0f} nm"
    )
    t_qs, t_dyn, dyn = phases(long.resolved(), key)
    steps, eq = int(dyn.n_trials), int(dyn.n_equilibrium)
    print(
        f"where the 200-block run's time goes: quasistatic phase {t_qs:.2f} s, dynamic phase "
        f"{t_dyn:.2f} s: {steps} trial steps ({eq} equilibrium steps), "
        f"{1e3 * t_dyn / steps:.2f} ms a step; switch at {float(dyn.t_switch):.4f} s"
    )
    fib = long.resolved().fibril
    u, s = np.asarray(res.block_displacement[k - 1]), np.asarray(res.spring_force[k - 1])
    plastic = (u[:-1] - u[1:]) / float(fib.block_length) - s / float(fib.modulus * fib.area)
    print(
        f"springs yielded (plastic strain above 1e-4 at the end): {int(np.sum(plastic > 1e-4))} "
        f"of {fib.n_blocks - 1}, the largest {float(np.max(plastic)):.4f}"
    )
    e = res.energy
    print(
        f"energy: W {float(e['external_work'][k - 1]):.4e} pN·nm, fibril "
        f"{float(e['dissipated_fibril'][k - 1]):.4e}, ringing and settling booked "
        f"{float(e['dissipated_relaxation'][k - 1]):.3e}, balance error "
        f"{float(e['balance_error'][k - 1]) / float(e['external_work'][k - 1]):.2e} of W; "
        f"largest spring force {float(np.max(res.spring_force[:k])) * 1e-6:.3f} µN"
    )


if __name__ == "__main__":
    main()
