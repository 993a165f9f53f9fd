"""`sbhl sweep`: one ensemble of seeds per value of one parameter, metrics against the value."""

from __future__ import annotations

import dataclasses
import time

import jax

from ..runs import ensemble, runfile  # ensemble through the module: tests replace the run
from ..study import rundir
from .common import (
    EXIT,
    CLIError,
    add_command,
    add_config_args,
    add_metric_args,
    refuse_unused_max_steps,
    seed_list,
    version,
)
from .lifecycle import RunFolder, log

EXAMPLES = """examples:
  sbhl sweep --param population.density=5,10,15,20,25 --seeds 8 --out runs/density
  sbhl sweep --preset smoke --param population.n_bonds=0,2,4 --seeds 2
  sbhl sweep --param population.density=5,15,25 --seeds 8 --scheduler tcp://10.0.0.5:8786
"""


def add_parser(sub):
    p = add_command(
        sub,
        "sweep",
        "one ensemble of seeds per value of one parameter, metrics vs value",
        EXAMPLES,
    )
    add_config_args(p, "sweep")
    p.add_argument(
        "--param",
        required=True,
        metavar="SECTION.KEY=V1,V2,...",
        help="the parameter and its values",
    )
    p.add_argument("--chunk-size", type=int, default=2000, help="trial steps per jitted chunk")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes for each value's seeds (default: one per core)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="run the seeds on the Dask cluster at ADDRESS (e.g. tcp://10.0.0.5:8786; needs the dask extra)",
    )
    p.add_argument(
        "--resume", action="store_true", help="skip the values already finished in --out"
    )
    add_metric_args(p)


def _parse_param(text):
    name, sep, values = text.partition("=")
    parts = name.strip().split(".")
    if not sep or not values.strip() or not 1 <= len(parts) <= 2:
        raise CLIError(f"--param {text!r}: expected section.key=v1,v2,...")
    vals = [runfile.parse_value(v.strip()) for v in values.split(",")]
    return name.strip(), vals


def _value_configs(base, name, values):
    """Every value's config, built (and checked) before any run starts."""
    configs = [
        runfile.apply(base, runfile.set_table(name, v), f"--param {name}={v}").resolved()
        for v in values
    ]
    refuse_unused_max_steps(base)
    if base.max_polymers_per_block is None:
        # one padded width for every value (a sweep over D): one compiled program, not one per
        # value; padded slots carry no polymer and the first polymers of a block stay the same
        width = max(c.slots_per_block for c in configs)
        configs = [dataclasses.replace(c, max_polymers_per_block=width) for c in configs]
    return configs


def run(args, argv):
    folder = RunFolder.checked(args, "sweep")
    base = runfile.build("simulate", args.preset, args.config, args.set)
    name, values = _parse_param(args.param)
    if name in ("solver.max_steps",):
        raise CLIError(f"--param {name}: has no effect on a chain run (it sizes pull's buffer)")
    seeds = seed_list(args)
    configs = _value_configs(base, name, values)
    config_toml = runfile.to_toml(
        base.resolved(), f"sbhl sweep: base config (preset {args.preset})"
    )
    fp = runfile.fingerprint(config_toml + f"{name}={values!r}", seeds, version())
    spec = {"seeds": seeds, "param": name, "values": values}
    old = folder.prepare(fp, config_toml, spec)
    lengths = [[float(c.fibril.length), float(c.fibril.block_length)] for c in configs]
    folder.open(argv, fp, config_toml, old, {**spec, "lengths": lengths})
    advice = (
        "The values finished before are kept in values/; change the config and run again "
        "with --overwrite."
    )
    with folder.recording(resumable=True, advice=advice):
        _sweep_values(args, name, values, configs, seeds, folder)
    rundir.report(folder.out, args.kappa, args.window, method=args.method)
    return EXIT.ok


def _sweep_values(args, name, values, configs, seeds, folder: RunFolder):
    out = folder.out
    (out / "values").mkdir(exist_ok=True)
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in seeds])
    for i, (v, cfg) in enumerate(zip(values, configs, strict=True)):
        path = out / "values" / f"{i}.npz"
        if path.exists():
            log(args, f"{name} = {v}: finished before, kept")
            continue
        log(args, f"{name} = {v} ({i + 1}/{len(values)}), {len(seeds)} seeds")
        t0 = time.perf_counter()
        res = ensemble.simulate_ensemble(
            cfg,
            keys,
            chunk_size=args.chunk_size,
            progress=not args.quiet,
            workers=args.workers,
            scheduler=args.scheduler,
        )
        rundir.save_npz(path, rundir.result_arrays(res))
        folder.info["timings"][str(v)] = {"wall_s": time.perf_counter() - t0}
        folder.save()
    folder.finish()
