"""`sbhl simulate`: the fibril chain, one run per seed, checkpointed every chunk (`--resume`)."""

from __future__ import annotations

import shutil
import time

import jax

from ..runs import runfile
from ..runs import simulate as simulation  # through the module: tests replace the run
from ..runs.checkpoint import Checkpoint
from ..study import rundir
from .common import (
    EXIT,
    add_command,
    add_config_args,
    add_metric_args,
    refuse_unused_max_steps,
    seed_list,
    version,
)
from .lifecycle import RunFolder, log

EXAMPLES = """examples:
  sbhl simulate --preset paper --out runs/fig6          # the paper's Fig. 6 case, ~1 min on 2 cores
  sbhl simulate --preset smoke --seeds 4 --out runs/smoke
  sbhl simulate --config my_run.toml --set population.density=10 --set thresholds=stochastic
  sbhl simulate --preset paper --out runs/fig6 --resume  # continue a killed run
"""


def add_parser(sub):
    p = add_command(
        sub,
        "simulate",
        "run the fibril chain (one run per seed), checkpointed every chunk",
        EXAMPLES,
    )
    add_config_args(p, "simulate")
    p.add_argument("--chunk-size", type=int, default=2000, help="trial steps between checkpoints")
    p.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    add_metric_args(p)


def run(args, argv):
    folder = RunFolder.checked(args, "simulate")
    config = runfile.build("simulate", args.preset, args.config, args.set).resolved()
    refuse_unused_max_steps(config)
    seeds = seed_list(args)
    config_toml = runfile.to_toml(config, f"sbhl simulate: resolved config (preset {args.preset})")
    fp = runfile.fingerprint(config_toml, seeds, version())
    old = folder.prepare(fp, config_toml, {"seeds": seeds})
    out = folder.out
    if old is not None and old.get("status") == "complete":
        log(args, f"{out}: already complete; redrawing")
        rundir.report(out, args.kappa, args.window, method=args.method)
        return EXIT.ok

    lengths = [float(config.fibril.length), float(config.fibril.block_length)]
    folder.open(argv, fp, config_toml, old, {"seeds": seeds, "lengths": lengths})
    log(args, f"sbhl simulate -> {out}")
    # a failure keeps the checkpoint: it is where the run failed, for a look with sb.Checkpoint
    with folder.recording(
        resumable=True, advice="Change the config and run again with --overwrite."
    ):
        _simulate_seeds(args, config, seeds, folder)
    rundir.report(out, args.kappa, args.window, method=args.method)
    return EXIT.ok


def _simulate_seeds(args, config, seeds, folder: RunFolder):
    out, info = folder.out, folder.info
    per_seed = []
    for seed in seeds:
        ck_dir = out / "checkpoint" / f"seed_{seed}"
        done_path = ck_dir / "result.npz"
        if done_path.exists():
            log(args, f"seed {seed}: finished before, loaded")
            per_seed.append(rundir.load_npz(done_path))
            continue
        ckpt = Checkpoint(ck_dir)
        t0 = time.perf_counter()
        res = simulation.simulate(
            config,
            jax.random.PRNGKey(seed),
            chunk_size=args.chunk_size,
            progress=not args.quiet,
            checkpoint=ckpt,
        )
        wall = time.perf_counter() - t0
        resumed = bool(ckpt.resumed["quasistatic"] or ckpt.resumed["dynamic"])
        if resumed:
            log(args, f"seed {seed}: resumed from checkpoint (chunks {ckpt.chunks})")
        arrays = rundir.result_arrays(res)
        rundir.save_npz(done_path, arrays)
        per_seed.append(arrays)
        info["timings"][str(seed)] = {
            "wall_s": wall,  # the first seed of a process includes compilation
            "resumed": resumed,
            "trial_steps": int(arrays["stats.trial_steps"]),
        }
        folder.save()
        log(args, f"seed {seed}: {wall:.1f} s, {int(arrays['stats.trial_steps'])} trial steps")

    rundir.save_npz(out / "results.npz", rundir.stack(per_seed))
    folder.finish()
    shutil.rmtree(out / "checkpoint", ignore_errors=True)
