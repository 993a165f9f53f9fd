"""Time to the first result of the paper case, in new processes.

    python benchmarks/bench_startup.py [--repeats 3]

Each case starts fresh Python processes and times them end to end, median of
`--repeats`:
- cold: a new process's first `sb.simulate(sb.ChainConfig(), key)` with an empty
  compilation cache (everything compiled), from the process's start to the result;
- warm: the same with the cache the cold runs filled (the library turns the cache on by
  default at its first entry-point call);
- warm CLI: `sbhl simulate --preset paper --quiet` with that cache.
The run's own time, compiled, is measured in the same processes (a second `simulate`
call), and each Python figure is given as that process's run + its overhead (median over
the processes); the CLI's against the median run.
"""

import argparse
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

FIRST_RUN = """
import time
t0 = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import sbhl_jax as sb
t_import = time.perf_counter() - t0
key = jax.random.PRNGKey(0)
res = sb.simulate(sb.ChainConfig(), key)
jax.block_until_ready(res.time)
t_first = time.perf_counter() - t0
t1 = time.perf_counter()
res = sb.simulate(sb.ChainConfig(), key)
jax.block_until_ready(res.time)
print(f"TIMES {t_import:.3f} {t_first:.3f} {time.perf_counter() - t1:.3f}")
"""


def timed(cmd, env):
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"{cmd[:3]} failed:\n{out.stderr[-3000:]}")
    return wall, out.stdout


def python_first(env):
    """(seconds from the process's start to its first result: its wall time less the second
    run's, the import's, the second run's)."""
    wall, stdout = timed([sys.executable, "-c", FIRST_RUN], env)
    t_import, _, t_run = (float(x) for x in stdout.split("TIMES")[1].split())
    return wall - t_run, t_import, t_run


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    root = pathlib.Path(tempfile.mkdtemp(prefix="sbhl-startup-"))
    base = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    warm_cache = root / "warm"
    cold, warm, cli, runs = [], [], [], []
    for i in range(args.repeats):
        env = dict(base, SBHL_CACHE_DIR=str(root / f"cold-{i}"))
        wall, _, t_run = python_first(env)
        cold.append(wall)
        runs.append(t_run)
        print(f"cold {i}: {wall:.1f} s (run {t_run:.2f} s)", flush=True)
    env = dict(base, SBHL_CACHE_DIR=str(warm_cache))
    python_first(env)  # fills the cache the warm cases load
    for i in range(args.repeats):
        wall, t_import, t_run = python_first(env)
        warm.append(wall)
        runs.append(t_run)
        print(f"warm {i}: {wall:.1f} s (import {t_import:.1f} s, run {t_run:.2f} s)", flush=True)
    sbhl = pathlib.Path(sys.executable).with_name("sbhl")
    for i in range(args.repeats):
        out = root / f"cli-{i}"
        wall, _ = timed(
            [str(sbhl), "simulate", "--preset", "paper", "--quiet", "--out", str(out)], env
        )
        cli.append(wall)
        print(f"warm CLI {i}: {wall:.1f} s", flush=True)
    run = statistics.median(runs)
    print(f"\nthe run, compiled: {run:.2f} s (median of {len(runs)})")
    # a process's own run is the baseline of its first result: on a shared machine the same
    # compiled run takes 1.8-4.6 s from one process to the next
    for name, walls, own, goal in (
        ("cold first simulate", cold, runs[: len(cold)], "compile at most 12 s"),
        ("warm first simulate", warm, runs[len(cold) :], "at most the run + 2 s"),
    ):
        over = statistics.median(w - r for w, r in zip(walls, own, strict=True))
        print(f"{name}: {statistics.median(walls):.1f} s = its run + {over:.1f} s ({goal})")
    m = statistics.median(cli)
    print(
        f"warm sbhl simulate --preset paper: {m:.1f} s = run + {m - run:.1f} s (at most the run + 3 s)"
    )


if __name__ == "__main__":
    main()
