"""`sbhl pull`: polymers pulled to a shared extension (paper Figs. 4-5), one run per seed."""

from __future__ import annotations

import time

import jax

from ..polymer.population import sample_population
from ..polymer.protocol import load_unload
from ..polymer.pull import pull
from ..runs import runfile
from ..study import rundir
from .common import EXIT, add_command, add_config_args, seed_list, version
from .lifecycle import RunFolder, bar, log, progress_line

EXAMPLES = """examples:
  sbhl pull --preset paper --out runs/pull                # one polymer, N = 4, 10³ nm/s (Fig. 4)
  sbhl pull --set pull.n_polymers=100 --set pull.speed=1e4 --seeds 3
  sbhl pull --set "pull.waypoints=[100, 40, 150, 70, 300]"  # load-unload (Fig. 5)
"""


def add_parser(sub):
    p = add_command(sub, "pull", "pull polymers to a shared extension (paper Figs. 4-5)", EXAMPLES)
    add_config_args(p, "pull")


def run(args, argv):
    folder = RunFolder.checked(args, "pull")
    config = runfile.build("pull", args.preset, args.config, args.set)
    seeds = seed_list(args)
    config_toml = runfile.to_toml(config, f"sbhl pull: resolved config (preset {args.preset})")
    fp = runfile.fingerprint(config_toml, seeds, version())
    old = folder.prepare(fp, config_toml, {"seeds": seeds})
    folder.open(argv, fp, config_toml, old, {"seeds": seeds})
    log(args, f"sbhl pull -> {folder.out}")
    with folder.recording(
        resumable=False, advice="Change the config and run again with --overwrite."
    ):
        _pull_seeds(args, config, seeds, folder)
    rundir.report(folder.out)
    return EXIT.ok


def _pull_seeds(args, config, seeds, folder: RunFolder):
    pp = config.pull
    timings = folder.info["timings"]
    protocol = load_unload(pp.speed, list(pp.waypoints)) if pp.waypoints else None
    per_seed = []
    started = time.perf_counter()
    for i, seed in enumerate(seeds):
        # one jitted pull per seed: the bar advances by seeds; the first one compiles
        what = "compiling and pulling" if i == 0 else "pulling"
        progress_line(args, f"{bar(i / len(seeds))} seed {seed} ({i + 1}/{len(seeds)}): {what}")
        k_pop, k_theta = jax.random.split(jax.random.PRNGKey(seed))
        pop = sample_population(k_pop, pp.n_polymers, config.population.n_bonds, config.population)
        t0 = time.perf_counter()
        res = pull(
            pop,
            config.polymer,
            pp.speed,
            pp.x_max,
            thresholds=pp.thresholds,
            key=k_theta if pp.thresholds == "stochastic" else None,
            protocol=protocol,
            solver=config.solver,
        )
        timings[str(seed)] = {"wall_s": time.perf_counter() - t0}
        timings[str(seed)]["steps"] = int(res.n_steps)
        per_seed.append(rundir.result_arrays(res))
    progress_line(
        args,
        f"{bar(1.0)} {len(seeds)} seed(s) pulled, {sum(t['steps'] for t in timings.values())} "
        f"steps ({time.perf_counter() - started:.1f} s)",
        end=True,
    )
    rundir.save_npz(folder.out / "results.npz", rundir.stack(per_seed))
    folder.finish()
