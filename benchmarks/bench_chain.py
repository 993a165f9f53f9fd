"""Paper-scale chain run: 100 blocks, D = 25/nm (50 000 polymers),
N = 8, φ = 1, deterministic thresholds, seed 0, to full detachment.

Prints, all timed in this process on this machine:
- compile time and run time (median of --repeats) of the default step program, its
  trial steps and polymer-steps/s, and where its trial steps went;
- the plain fixed-step float64 scan (benchmarks/fixed_step_reference.py: dt = 1e-5 s,
  6 Newton iterations) and the speed-up over it (--baseline-repeats, 0 to skip);
  the speed-up also as the median of pairs timed back to back (a run right after
  each baseline; one pair at the default of 1): this host's speed drifts up to 2x
  within minutes, and a pair drifts least (an ensemble lasts five runs, too long for
  a pair to share a phase);
- the accuracy table: the crack metrics against a float64 run with every step
  tolerance 4x tighter, and both runs' energy balance (--no-accuracy to skip);
- with --seeds K an ensemble of K seeds (`simulate_ensemble`: one single-threaded
  worker process per core), cold (workers start and load or compile) and warm;
- with --numpy the NumPy/SciPy baseline on the same population and tolerances.

- with --full-width the same run stepping every polymer (no narrowing, MODEL.md "Slot layout");
- with --levels each column level's trial steps and time, in this process and in a
  one-thread process pinned to a core (an ensemble worker's setup), and the floor they
  set on an ensemble: K seeds on P one-thread workers take at least ceil(K / P) one-thread
  runs, so ceil(K / P) x (one-thread run / this run) of this process's runs.

    python benchmarks/bench_chain.py [--repeats 3] [--baseline-repeats 1] [--seeds 8] [--numpy]
        [--full-width] [--levels]
"""

import argparse
import concurrent.futures
import dataclasses
import json
import math
import pathlib
import statistics
import subprocess
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.chain.quasistatic import column_levels  # noqa: E402
from sbhl_jax.runs.driver import Phase, drive, quasistatic_done  # noqa: E402
from sbhl_jax.runs.programs import compile_levels, narrowing_chunk, setup  # noqa: E402
from sbhl_jax.runs.result import to_result  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from fixed_step_reference import fixed_step_run, summary  # noqa: E402
from numpy_reference import run_reference  # noqa: E402

from sbhl_jax.runs import host, parallel  # noqa: E402

METRICS = ("peak_f_avg", "initiation_time", "critical_length", "stable_speed", "energy_dissipated")


def timed_run(cfg, key, chunk=4000):
    """(compile s, run s, result) of one quasistatic run through the library's driver;
    the compile time is the setup and every column level's program, compiled as
    `simulate` compiles them (side by side, a thread per core: `compile_levels`)."""
    t0 = time.perf_counter()
    tables, state = setup(key, cfg)
    jax.block_until_ready(state)
    n_threads = min(len(host.usable_cores()), len(column_levels(tables, cfg)))
    with concurrent.futures.ThreadPoolExecutor(n_threads) as pool:
        futures = compile_levels(state, tables, cfg, chunk, pool)
        for f in futures.values():
            f.result()  # the compile time: every level's program ready
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    state = drive(quasistatic_phase(cfg, narrowing_chunk(tables, cfg, chunk, futures)), state)
    jax.block_until_ready(state)
    return t_compile, time.perf_counter() - t0, to_result(state, cfg)


def quasistatic_phase(cfg, chunk):
    """The quasistatic phase of a run of `cfg` by `chunk(state)`, without progress lines."""
    return Phase(chunk=chunk, done=lambda s: quasistatic_done(s, cfg))


def level_timer(cfg, key, chunk=4000):
    """timer() -> (run s, {level: [columns, trial steps, s]}): one run through the
    library's chunk programs (compiled on the first call), each chunk timed."""
    tables, state0 = setup(key, cfg)
    widths = column_levels(tables, cfg)
    step = narrowing_chunk(tables, cfg, chunk)

    def timer():
        spent = {k: [w, 0, 0.0] for k, w in enumerate(widths)}

        def timed(state):
            level, n0 = int(state.level), int(state.n_trials)
            t0 = time.perf_counter()
            state = jax.block_until_ready(step(state))
            spent[level][1] += int(state.n_trials) - n0
            spent[level][2] += time.perf_counter() - t0
            return state

        t_run = time.perf_counter()
        drive(quasistatic_phase(cfg, timed), state0)
        return time.perf_counter() - t_run, spent

    return timer


def median_levels(samples):
    """(median run s, [(columns, trial steps, median s)]) of timer() samples."""
    levels = samples[0][1]
    rows = [
        (levels[k][0], levels[k][1], statistics.median(s[1][k][2] for s in samples))
        for k in sorted(levels)
    ]
    return statistics.median(s[0] for s in samples), rows


def print_levels(label, t_run, rows):
    print(f"per column level, {label}: run {t_run:.2f} s")
    for w, n, t in rows:
        print(
            f"  {w:4d} columns: {n:5d} trial steps, {t:6.2f} s, {1e6 * t / max(n, 1):5.0f} us a step"
        )


def balance(res):
    k = int(res.n_outputs) - 1
    return float(res.energy["balance_error"][k] / res.energy["external_work"][k])


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--n-blocks", type=int, default=100)
    ap.add_argument("--density", type=float, default=25.0)
    ap.add_argument("--n-bonds", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-repeats", type=int, default=1)
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--numpy", action="store_true", help="also time the NumPy baseline")
    ap.add_argument("--seeds", type=int, default=0, help="also time an ensemble of this many seeds")
    ap.add_argument(
        "--levels",
        action="store_true",
        help="also time each column level, here and in a one-thread pinned process",
    )
    ap.add_argument("--levels-one-thread", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument(
        "--full-width",
        action="store_true",
        help="also time the run stepping every polymer (SolverParams.column_levels = 1)",
    )
    args = ap.parse_args(argv)
    if args.levels_one_thread:
        # the child --levels starts, set up as an ensemble worker is before XLA starts:
        # pinned to one core, the workers' XLA flags and their compilation cache (so each
        # of the parent's calls loads the level programs rather than compiling them)
        host.pin_to_core(host.usable_cores()[0])
        parallel._init_worker()
    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=args.n_blocks, length=20.0 * args.n_blocks),
        population=sb.PopulationParams(density=args.density, n_bonds=args.n_bonds),
    ).resolved()
    key = jax.random.PRNGKey(0)
    n_poly = args.n_blocks * cfg.slots_per_block
    sol = cfg.solver
    print(f"devices: {jax.devices()}; {n_poly} polymers, N = {args.n_bonds}")
    print(
        f"step program: precision {sol.precision}, step control {sol.step_control}, "
        f"tolerances event {sol.event_tol:g} release {sol.release_tol:g} integration {sol.integration_tol:g}"
    )

    if args.levels_one_thread:
        timer = level_timer(cfg, key)
        timer()  # compiles (or loads) the level programs
        samples = [timer() for _ in range(max(args.repeats, 1))]
        print(json.dumps(samples))
        return

    runs, compiles = [], []
    for _ in range(max(args.repeats, 1)):
        t_c, t_run, res = timed_run(cfg, key)
        runs.append(t_run)
        compiles.append(t_c)
    t_compile = compiles[0]  # later repeats find the program in this process's cache
    t_run = statistics.median(runs)
    m = sb.crack_metrics(res)
    trials = int(res.stats["trial_steps"])
    print("stats:", {k: int(v) for k, v in res.stats.items()})
    print(f"compile time: {t_compile:.1f} s (target <= 30 s)")
    print(
        f"run time:     {t_run:.2f} s, median of {len(runs)} ({', '.join(f'{r:.2f}' for r in runs)}) "
        f"(target <= 5 s); {1e6 * t_run / trials:.0f} us per trial step"
    )
    print(f"polymer-steps/s (trial steps): {n_poly * trials / t_run:.3e}")

    if args.full_width:
        wide = dataclasses.replace(cfg, solver=dataclasses.replace(sol, column_levels=1))
        t_wide = statistics.median(timed_run(wide, key)[1] for _ in range(max(args.repeats, 1)))
        print(
            f"stepping every polymer (column_levels 1): {t_wide:.2f} s (median of "
            f"{max(args.repeats, 1)}); narrowing gives {t_wide / t_run:.2f}x"
        )

    if args.levels:
        # timed in pairs, this process then a one-thread child (a worker's setup), so a
        # pair shares the host's phase (its speed drifts up to 2x within minutes)
        timer = level_timer(cfg, key)
        timer()  # compiles the level programs
        child = [sys.executable, __file__, "--levels-one-thread", "--repeats", "1"]
        child += ["--n-blocks", str(args.n_blocks), "--density", str(args.density)]
        child += ["--n-bonds", str(args.n_bonds)]
        two, one = [], []
        for _ in range(max(args.repeats, 1)):
            two.append(timer())
            out = subprocess.run(child, capture_output=True, text=True, check=True)
            one.append(json.loads(out.stdout.strip().splitlines()[-1])[0])
            one[-1][1] = {int(k): v for k, v in one[-1][1].items()}
        n = len(two)
        print_levels(
            f"this process ({len(host.usable_cores())} cores, medians of {n})",
            *median_levels(two),
        )
        print_levels(f"one pinned thread (a worker; medians of {n})", *median_levels(one))
        ratios = [o[0] / t[0] for o, t in zip(one, two, strict=True)]
        ratio = statistics.median(ratios)
        k = args.seeds or 8
        per_worker = math.ceil(k / parallel.default_workers())
        print(
            f"one-thread run / this run, pairs: median {ratio:.2f}x "
            f"({', '.join(f'{r:.2f}' for r in ratios)}), so {k} seeds on "
            f"{parallel.default_workers()} one-thread workers take at least {per_worker} x "
            f"{ratio:.2f} = {per_worker * ratio:.2f} of this process's runs (before the "
            "workers' contention)"
        )

    if args.baseline_repeats:
        full = dataclasses.replace(cfg, loading=sb.LoadingParams(duration=0.2))
        run, times = fixed_step_run(full, key, dt=1e-5, newton_iters=6)
        compiled = run.lower().compile()
        base, paired = [], []
        for _ in range(args.baseline_repeats):
            t0 = time.perf_counter()
            force, crack = jax.block_until_ready(compiled())
            base.append(time.perf_counter() - t0)
            # the run again, right after: this host's speed drifts up to 2x within
            # minutes, and a ratio of two timings taken back to back drifts least
            paired.append(base[-1] / timed_run(cfg, key)[1])
        t_base = statistics.median(base)
        s = summary(force, crack, times)
        print(
            f"fixed-step float64 baseline (dt 1e-5 s, 6 Newton, {len(times)} steps): {t_base:.1f} s "
            f"(median of {len(base)}); peak F_int {s['peak_force'] / 1e6:.4f} uN, crack starts "
            f"{s['crack_start']:.5f} s, all detached {s['all_detached']:.5f} s"
        )
        print(f"speed-up over the baseline: {t_base / t_run:.1f}x (target >= 6x)")
        print(
            f"speed-up, each baseline over a run timed right after it: median "
            f"{statistics.median(paired):.1f}x ({', '.join(f'{r:.1f}' for r in paired)})"
        )

    if not args.no_accuracy:
        tight = dataclasses.replace(
            sol,
            precision="float64",
            event_tol=sol.event_tol / 4,
            release_tol=sol.release_tol / 4,
            integration_tol=sol.integration_tol / 4,
        )
        _, t_ref, ref = timed_run(dataclasses.replace(cfg, solver=tight), key)
        m_ref = sb.crack_metrics(ref)
        print(
            f"\naccuracy against float64 with 4x tighter tolerances ({int(ref.stats['trial_steps'])} "
            f"trial steps, {t_ref:.1f} s):"
        )
        print("| metric | default | reference | relative difference |\n|---|---|---|---|")
        for name in METRICS:
            d = m[name] / m_ref[name] - 1.0
            print(f"| {name} | {m[name]:.6g} | {m_ref[name]:.6g} | {d:+.2e} |")
        print(
            f"energy balance / external work: default {balance(res):.2e}, reference {balance(ref):.2e}"
        )

    if args.numpy:
        t0 = time.perf_counter()
        ref_np = run_reference(cfg, key)
        t_np = time.perf_counter() - t0
        print(
            f"NumPy baseline: {t_np:.1f} s, {ref_np['trial_steps']} trial steps; JAX speed-up "
            f"{t_np / t_run:.1f}x (target >= 10x)"
        )
    if args.seeds:
        keys = jax.random.split(key, args.seeds)
        warm = []
        for label in ["cold"] + ["warm"] * max(args.repeats, 1):
            t0 = time.perf_counter()
            ens = sb.simulate_ensemble(cfg, keys, parallel="processes")
            t_ens = time.perf_counter() - t0
            if label == "warm":
                warm.append(t_ens)
            per_run = np.asarray(ens.stats["wall_s"])
            print(
                f"ensemble of {args.seeds} ({label}, {parallel.default_workers()} pinned workers): "
                f"{t_ens:.1f} s = {t_ens / t_run:.2f}x the single run; a run in a worker "
                f"{np.median(per_run):.2f} s (median; {per_run.min():.2f}-{per_run.max():.2f})"
            )
        t_warm = statistics.median(warm)
        print(
            f"ensemble of {args.seeds}, warm: {t_warm:.1f} s (median of {len(warm)}) = "
            f"{t_warm / t_run:.2f}x the single run (target <= 4.5x)"
        )
        one = sb.simulate(cfg, keys[0])
        rel = {
            f: float(
                np.max(np.abs(np.asarray(getattr(ens, f))[0] - np.asarray(getattr(one, f))))
                / np.max(np.abs(np.asarray(getattr(one, f))))
            )
            for f in ("time", "crack_length", "interface_force", "block_detach_time")
        }
        print(
            "seed 0, one-thread worker against this process "
            f"({parallel.default_workers()} threads), max relative difference: "
            + ", ".join(f"{f} {d:.1e}" for f, d in rel.items())
            + f"; trial steps {int(ens.stats['trial_steps'][0])} and {int(one.stats['trial_steps'])}"
        )
        parallel.shutdown_pools()


if __name__ == "__main__":
    main()
