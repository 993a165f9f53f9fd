"""Vmapped pulls against the same pulls one after another: K speeds, log-spaced from
10^2 to 10^4 nm/s, of one bundle (default 20 polymers, N = 4) pulled to full detachment.

Prints the compile times, the median of `--repeat` runs of the K single pulls in
sequence and of the one vmapped call, and their ratio. A vmapped `lax.while_loop` copies
everything it carries at every step (lanes that are done keep their values by a select),
so the cost per step of the vmapped call grows with what the step loop carries: here a
window of `window_rows(max_steps)` rows, not the `max_steps` rows of the records.

    python benchmarks/bench_pull_batch.py [--lanes 8] [--n-polymers 20] [--n-bonds 4]
                                          [--max-steps 100000] [--repeat 3]
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.polymer.pull import window_rows  # noqa: E402


def median_time(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--lanes", type=int, default=8)
    ap.add_argument("--n-polymers", type=int, default=20)
    ap.add_argument("--n-bonds", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    params = sb.PolymerParams()
    pop = sb.sample_population(jax.random.PRNGKey(0), args.n_polymers, args.n_bonds)
    x_max = 1.05 * float(pop.contour_length.max())
    solver = sb.SolverParams(max_steps=args.max_steps, max_trials=10 * args.max_steps)
    speeds = jnp.logspace(2.0, 4.0, args.lanes)

    def one(v):
        return sb.pull(pop, params, v, x_max, solver=solver).force

    single = jax.jit(one)
    batched = jax.jit(jax.vmap(lambda v: sb.pull(pop, params, v, x_max, solver=solver)))
    t0 = time.perf_counter()
    jax.block_until_ready(single(speeds[0]))
    t_single_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = jax.block_until_ready(batched(speeds))
    t_batch_compile = time.perf_counter() - t0

    t_seq = median_time(lambda: [single(v) for v in speeds], args.repeat)
    t_vmap = median_time(lambda: batched(speeds).force, args.repeat)
    steps = np.asarray(res.n_steps) - 1
    print(f"devices: {jax.devices()}")
    print(
        f"{args.lanes} pulls of {args.n_polymers} polymers, N = {args.n_bonds}, "
        f"10^2-10^4 nm/s; max_steps {args.max_steps}, window {window_rows(args.max_steps)} rows"
    )
    print(f"accepted steps per pull: {steps.min()}-{steps.max()}")
    print(f"compile: single {t_single_compile:.1f} s, vmapped {t_batch_compile:.1f} s")
    print(
        f"run (median of {args.repeat}): {args.lanes} singles in sequence {t_seq:.3f} s, "
        f"one vmapped call {t_vmap:.3f} s; vmapped / sequence = {t_vmap / t_seq:.2f}"
    )


if __name__ == "__main__":
    main()
