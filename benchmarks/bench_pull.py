"""Throughput of the bundle pull: 10^5 polymers, N = 8,
pulled at 10^3 nm/s to full detachment on this machine's CPU.

Prints compile time, run time and polymer-steps per second, counted two ways:
over every trial step (accepted and rejected: the work done) and over accepted
steps only.

    python benchmarks/bench_pull.py [--n-polymers 100000] [--n-bonds 8] [--repeat 3]
                                    [--max-event-blocks 256]

The tables are made as `sb.pull` makes them, with the solver's event budget
(`SolverParams.max_event_blocks`, 256); make_tables' own default
is 64 (more rejected steps, each a little cheaper), which `--max-event-blocks 64` gives.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.polymer.pull import _pull_jit  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n-polymers", type=int, default=100_000)
    ap.add_argument("--n-bonds", type=int, default=8)
    ap.add_argument("--speed", type=float, default=1e3)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--precision", default="mixed", help='SolverParams.precision ("mixed" or "float64")'
    )
    ap.add_argument(
        "--max-event-blocks",
        type=int,
        default=sb.SolverParams().max_event_blocks,
        help="event budget per step (default: the solver's, as sb.pull uses)",
    )
    args = ap.parse_args(argv)

    params = sb.PolymerParams()
    pop = sb.sample_population(jax.random.PRNGKey(0), args.n_polymers, args.n_bonds)
    x_max = 1.05 * float(pop.contour_length.max())
    proto = sb.constant_speed(args.speed, x_max)
    solver = sb.SolverParams(
        max_steps=200_000,
        max_trials=1_000_000,
        precision=args.precision,
        max_event_blocks=args.max_event_blocks,
    )
    tables = sb.make_tables(pop, max_event_blocks=solver.max_event_blocks)

    t0 = time.perf_counter()
    compiled = _pull_jit.lower(tables, params, proto, solver).compile()
    t_compile = time.perf_counter() - t0
    runs = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = compiled(tables, params, proto, solver)
        jax.block_until_ready(res.force)
        runs.append(time.perf_counter() - t0)
    best = sorted(runs)[len(runs) // 2]  # the median
    trials, steps = int(res.n_trials), int(res.n_steps) - 1
    p = args.n_polymers
    print(f"devices: {jax.devices()}")
    print(
        f"bundle: {p} polymers, N = {args.n_bonds}, v = {args.speed:g} nm/s, "
        f"event budget {solver.max_event_blocks}, result = {sb.RESULTS(int(res.result)).name}"
    )
    print(
        f"detached at x = {float(res.extension[int(res.n_steps) - 1]):.1f} nm; "
        f"attached at end: {int(res.n_attached[int(res.n_steps) - 1])}"
    )
    print(
        f"steps: {steps} accepted, {trials - steps} rejected, {int(res.n_forced)} forced at dt_min"
    )
    print(f"compile time: {t_compile:.2f} s")
    print(
        f"run time (median of {args.repeat}): {best:.3f} s ({', '.join(f'{r:.2f}' for r in runs)})"
    )
    print(f"polymer-steps/s (trial steps):    {p * trials / best:.3e}")
    print(f"polymer-steps/s (accepted steps): {p * steps / best:.3e}")
    print("target: 2.0e+08 polymer-steps/s")


if __name__ == "__main__":
    main()
