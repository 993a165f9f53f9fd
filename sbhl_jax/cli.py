"""The `sbhl` command line: simulate, pull, sweep, figure, cohesive, fit, report.

Every run writes a run directory (`rundir.py`); `sbhl report` redraws it
without re-running. `sbhl simulate` checkpoints every chunk and continues a
killed run with `--resume` (`checkpoint.py`).
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import math
import os
import pathlib
import shutil
import subprocess
import sys
import time

EXAMPLES = {
    "simulate": """examples:
  sbhl simulate --preset paper --out runs/fig6          # the paper's Fig. 6 case, ~1 min on 2 cores
  sbhl simulate --preset smoke --seeds 4 --out runs/smoke
  sbhl simulate --config my_run.toml --set population.density=10 --set thresholds=stochastic
  sbhl simulate --preset paper --out runs/fig6 --resume  # continue a killed run
""",
    "pull": """examples:
  sbhl pull --preset paper --out runs/pull                # one polymer, N = 4, 10³ nm/s (Fig. 4)
  sbhl pull --set pull.n_polymers=100 --set pull.speed=1e4 --seeds 3
  sbhl pull --set "pull.waypoints=[100, 40, 150, 70, 300]"  # load-unload (Fig. 5)
""",
    "cohesive": """examples:
  sbhl cohesive --out results/cohesive                  # D = 5..25/nm, 8 seeds, paper scale (~15 min)
  sbhl cohesive --densities 10 25 --seeds 2 --n-blocks 20 --out results/cohesive_quick
""",
    "sweep": """examples:
  sbhl sweep --param population.density=5,10,15,20,25 --seeds 8 --out runs/density
  sbhl sweep --preset smoke --param population.n_bonds=0,2,4 --seeds 2
  sbhl sweep --param population.density=5,15,25 --seeds 8 --scheduler tcp://10.0.0.5:8786
""",
    "figure": """examples:
  sbhl figure 4                 # paper Fig. 4 into results/fig4
  sbhl figure 9 --quick         # Fig. 9 on 20 blocks and 2 seeds
  sbhl figure all --quick --out results/quick
""",
    "report": """examples:
  sbhl report runs/fig6         # metrics.json and the PNGs again, from results.npz
  sbhl report runs/fig6 --kappa 2 --window 3
""",
    "fit": """examples (public curves: git clone https://github.com/galvanetto/Fodis ../Fodis,
Apache-2.0; the README's "AFM force curves" says more):
  sbhl fit "../Fodis/Datasets/TXT universal import files/104_CNGA1_selected.txt" --max-curves 8 --out runs/fit
  sbhl fit "../Fodis/Datasets/JPK example files/jpk-force" --out runs/jpk   # a folder (--strict)
  sbhl fit my_curve.csv --speed 1000 --out runs/mine --overwrite

exit status: 0 converged, 2 bad input, 3 not converged (uncertainties unavailable), 1 failed
""",
}

# figure name -> (script, its arguments, what --quick adds)
FIGURES = {
    "4": ("fig4_polymer_pulling.py", [], []),
    "5": ("fig5_load_unload.py", [], []),
    **{
        str(n): ("parametric_study.py", ["--fig", str(n)], ["--n-blocks", "20", "--seeds", "2"])
        for n in (6, 7, 8, 9, 10, "L")
    },
    "11": ("fig11_12_fibril_breakage.py", [], ["--reduced"]),
    "12": ("fig11_12_fibril_breakage.py", [], ["--reduced"]),
    "A2.1": ("figA21_solver_comparison.py", [], []),
}
FIGURE_DIRS = {"11": "fig11_12", "12": "fig11_12", "A2.1": "figA21"}


#: The choices of `sbhl fit` (`afm.fit.VARIANTS`, `afm.fit.UNCERTAINTY_METHODS`): here, so
#: that the parser needs no JAX import.
FIT_VARIANTS = ("shared", "offset", "hierarchical", "hierarchical+offset")
FIT_UNCERTAINTY = ("sandwich", "hessian", "bootstrap")
FIT_POINTS = ("curve", "branches")


class EXIT(enum.IntEnum):
    """Exit statuses of `sbhl`: scripts can tell a bad call from a failed or unfinished run."""

    ok = 0
    failed = 1  # the run started and failed: its run.json says "failed" and why
    bad_input = 2  # refused before any work (argparse uses 2 too)
    not_converged = 3  # `sbhl fit`: the optimiser stopped before convergence
    interrupted = 130  # Ctrl-C (128 + SIGINT, the shell's convention)


class CLIError(ValueError):
    """Bad command-line input: printed as `sbhl: error: ...`, exit status 2."""


class RunFailed(RuntimeError):
    """A run that started and failed; its run.json already says so. Exit status 1."""


def _config_args(p, kind):
    p.add_argument(
        "--preset", default="paper", help="starting config: paper or smoke (default: paper)"
    )
    p.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="F.toml",
        help="run file(s), applied in order",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one field, after the run files (repeatable)",
    )
    p.add_argument("--seeds", type=int, default=1, help="number of seeds (default: 1)")
    p.add_argument(
        "--first-seed", type=int, default=0, help="seeds are first-seed, first-seed+1, ..."
    )
    p.add_argument("--out", default=None, help=f"run directory (default: runs/{kind}-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--overwrite", action="store_true", help="replace a run already in --out")


def _metric_args(p):
    p.add_argument(
        "--method",
        choices=("breakpoint", "runaway"),
        default="breakpoint",
        help="end of the stable regime: a two-segment fit (default) or the running-speed rule",
    )
    p.add_argument("--kappa", type=float, default=3.0, help="runaway factor of SPEC 8 (default: 3)")
    p.add_argument(
        "--window",
        type=int,
        default=1,
        help="jumps in the running crack speed (--method runaway; default: 1)",
    )


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="sbhl",
        description="sbhl-jax: a collagen fibril sliding on polymers with sacrificial bonds and "
        "hidden length (Wang & Elbanna). Units: nm, pN, s.",
        epilog="run `sbhl COMMAND --help` for each command's options and examples",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name, help_):
        return sub.add_parser(
            name,
            help=help_,
            description=help_,
            epilog=EXAMPLES[name],
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )

    p = add("simulate", "run the fibril chain (one run per seed), checkpointed every chunk")
    _config_args(p, "simulate")
    p.add_argument("--chunk-size", type=int, default=2000, help="trial steps between checkpoints")
    p.add_argument("--resume", action="store_true", help="continue the interrupted run in --out")
    _metric_args(p)

    p = add("pull", "pull polymers to a shared extension (paper Figs. 4-5)")
    _config_args(p, "pull")

    p = add("sweep", "one ensemble of seeds per value of one parameter, metrics vs value")
    _config_args(p, "sweep")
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
    _metric_args(p)

    p = add("figure", "reproduce a paper figure by running its script in experiments/")
    p.add_argument(
        "name",
        choices=[*FIGURES, "all"],
        help="figure number (4-12), L (chain-length study), A2.1, or all",
    )
    p.add_argument("--out", default="results", help="parent folder (default: results)")
    p.add_argument("--quick", action="store_true", help="reduced sizes where the script has them")

    p = add("fit", "fit polymer parameters to AFM force curves")
    p.add_argument("files", nargs="+", help="AFM curve files or folders (sb.load_afm)")
    p.add_argument("--out", default=None, help="run directory (default: runs/fit-<time>)")
    p.add_argument(
        "--speed", type=float, default=500.0, help="nm/s where a file does not say (default 500)"
    )
    p.add_argument("--max-curves", type=int, default=None, help="fit the first N curves only")
    p.add_argument(
        "--max-iter",
        type=int,
        default=500,
        help="optimiser iterations per stage (Newton trial steps)",
    )
    # the choices are checked by `check_args`, not argparse: a one-line error, exit status 2
    p.add_argument(
        "--variant",
        metavar="{" + ",".join(FIT_VARIANTS) + "}",
        default="shared",
        help="model: one b (shared), a force offset per curve, b per curve about a fitted "
        "log-normal population (hierarchical), or both (default shared)",
    )
    p.add_argument(
        "--uncertainty",
        metavar="{" + ",".join(FIT_UNCERTAINTY) + "}",
        default="sandwich",
        help="covariance behind the ± (default sandwich: robust, clustered by curve)",
    )
    p.add_argument(
        "--n-bootstrap", type=int, default=200, help="bootstrap resamples, >= 2 (default 200)"
    )
    p.add_argument(
        "--cv-folds",
        type=int,
        default=5,
        help="K-fold cross-validated PIT over curves in the report (default 5; 0: off; "
        "at most one fold per curve)",
    )
    p.add_argument(
        "--points",
        metavar="{" + ",".join(FIT_POINTS) + "}",
        default="curve",
        help="samples of the force loss: the whole curve (default) or the rising branches",
    )
    p.add_argument(
        "--compare-variants",
        action="store_true",
        help="also fit every variant and the per-peak WLC fits: residual ratio, parameters, "
        "AIC, BIC in the report",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="folds and bootstrap resamples, >= 0 (default 0)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace what is already in --out")
    p.add_argument(
        "--strict",
        action="store_true",
        help="fail on an unreadable file in a folder (default: skip it with a warning)",
    )
    p.add_argument("--quiet", action="store_true", help="no stage messages, no progress bar")

    p = add("cohesive", "the interface's traction-slip law per density, and a fitted bilinear law")
    p.add_argument(
        "--densities",
        type=float,
        nargs="+",
        default=[5.0, 10.0, 15.0, 20.0, 25.0],
        help="polymer densities D (1/nm; default: the paper's Fig. 8, 5 10 15 20 25)",
    )
    p.add_argument("--n-bonds", type=int, default=8, help="sacrificial bonds N (default: 8)")
    p.add_argument("--mineralization", type=float, default=1.0, help="φ (default: 1)")
    p.add_argument("--n-blocks", type=int, default=100, help="blocks of 20 nm (default: 100)")
    p.add_argument("--seeds", type=int, default=8, help="seeds 0..n-1 per density (default: 8)")
    p.add_argument("--out", default="results/cohesive", help="output folder")
    p.add_argument(
        "--cache",
        default=None,
        help="folder of stored runs, shared with the studies (default: OUT/../cache)",
    )
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: cores)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")

    p = add("report", "recompute metrics and redraw the figures of a run directory")
    p.add_argument("run_dir")
    _metric_args(p)
    return ap


# ---------------------------------------------------------------------------- helpers


def _out_dir(args, kind) -> pathlib.Path:
    if args.out:
        return pathlib.Path(args.out)
    return pathlib.Path("runs") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}"


def _prepare(out: pathlib.Path, args, kind: str, fingerprint: str, config_toml: str, spec: dict):
    """Check `out` before any work: refuse to mix runs, say why. Returns the old run.json."""
    from . import runfile
    from .rundir import read_json

    info_path = out / "run.json"
    if getattr(args, "resume", False):
        if not info_path.exists():
            raise CLIError(f"--resume: {out} holds no run (no run.json); start it without --resume")
        old = read_json(info_path)
        if old.get("kind") != kind:
            raise CLIError(f"--resume: {out} holds a {old.get('kind')} run, not a {kind} run")
        if old.get("status") == "failed":
            raise CLIError(
                f"--resume: the run in {out} failed ({old.get('error')}); resumed, it would fail "
                "the same way: change the config and pass --overwrite"
            )
        if old.get("fingerprint") != fingerprint:
            why = []
            if old.get("package_version") != _version():
                why.append(f"package version {old.get('package_version')} -> {_version()}")
            why += runfile.diff((out / "config.toml").read_text(), config_toml)
            why += [f"{k}: {old.get(k)} -> {v}" for k, v in spec.items() if old.get(k) != v]
            raise CLIError(
                f"--resume: {out} was run with another config, so its checkpoint cannot continue "
                "this one: " + ("; ".join(why) or "fingerprint differs")
            )
        return read_json(info_path)
    if info_path.exists():
        if not args.overwrite:
            try:
                old = read_json(info_path)
            except ValueError:  # not JSON: still somebody's run.json, kept
                old = {}
            status = old.get("status")
            if status == "failed":
                what = f"a failed run ({old.get('error')}); pass --overwrite to replace it"
            elif status == "complete" or not hasattr(args, "resume"):
                what = f"a {status} run; pass --overwrite to replace it"
            else:  # running (or killed) and interrupted runs of simulate and sweep continue
                what = "a run; pass --resume to continue it, --overwrite to replace it"
            raise CLIError(f"{out} already holds {what}, or choose another --out")
        # only what a run writes: --out may be a folder that holds other things too
        for name in RUN_FILES:
            for path in out.glob(name):
                shutil.rmtree(path) if path.is_dir() else path.unlink()
    return None


def _open_run(out: pathlib.Path, args, argv, kind: str, fingerprint: str, config_toml, old, fields):
    """Write the resolved config and a "running" run.json into `out` (after `_prepare`);
    `fields` are the kind's own run.json entries. Returns the run.json dict."""
    from . import rundir

    out.mkdir(parents=True, exist_ok=True)
    rundir.write_atomic(out / "config.toml", config_toml)
    info = {
        "kind": kind,
        "preset": args.preset,
        **fields,
        "fingerprint": fingerprint,
        "status": "running",
        **rundir.provenance(argv),
        "timings": (old or {}).get("timings", {}),
    }
    rundir.write_json(out / "run.json", info)
    return info


RUN_FILES = (
    *("run.json", "config.toml", "results.npz", "metrics.json", "sweep.csv", "*.png"),
    *("checkpoint", "values"),
)


def _version():
    from . import __version__

    return __version__


def _seeds(args):
    return list(range(args.first_seed, args.first_seed + args.seeds))


def check_args(args) -> None:
    """The options every command shares, checked before any work (CLIError: exit status 2)."""
    a = vars(args)
    if "seeds" in a and args.seeds < 1:
        raise CLIError(f"--seeds must be >= 1, got {args.seeds}")
    if "first_seed" in a and args.first_seed < 0:
        # the seeds are the keys PRNGKey(seed): negative ones would wrap onto other runs' keys
        raise CLIError(f"--first-seed must be >= 0, got {args.first_seed}")
    if a.get("resume") and a.get("overwrite"):
        raise CLIError("--resume continues the run in --out, --overwrite replaces it: pass one")
    if "kappa" in a and not (math.isfinite(args.kappa) and args.kappa > 0):
        raise CLIError(f"--kappa must be finite and > 0, got {args.kappa}")
    if "window" in a and args.window < 1:
        raise CLIError(f"--window must be >= 1 (jumps), got {args.window}")
    if "chunk_size" in a and args.chunk_size < 1:
        raise CLIError(f"--chunk-size must be >= 1, got {args.chunk_size}")
    if "speed" in a and not (math.isfinite(args.speed) and args.speed > 0):
        raise CLIError(f"--speed must be finite and > 0 nm/s, got {args.speed}")
    if "max_iter" in a and args.max_iter < 0:
        raise CLIError(f"--max-iter must be >= 0, got {args.max_iter}")
    if a.get("max_curves") is not None and args.max_curves < 1:
        raise CLIError(f"--max-curves must be >= 1, got {args.max_curves}")
    for name, choices in (
        ("variant", FIT_VARIANTS),
        ("uncertainty", FIT_UNCERTAINTY),
        ("points", FIT_POINTS),
    ):
        if name in a and a[name] not in choices:
            raise CLIError(f"--{name} must be one of {', '.join(choices)}, got {a[name]!r}")
    if "n_bootstrap" in a and args.n_bootstrap < 2:
        raise CLIError(f"--n-bootstrap must be >= 2, got {args.n_bootstrap}")
    if "cv_folds" in a and (args.cv_folds == 1 or args.cv_folds < 0):
        raise CLIError(f"--cv-folds must be 0 (off) or >= 2, got {args.cv_folds}")
    if "seed" in a and args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")


def _refuse_unused_max_steps(config):
    """solver.max_steps sizes the output buffer of `pull` only: on a chain run it would do
    nothing, silently. Refused, so that nobody believes it bounds the run."""
    from .params import SolverParams

    default = SolverParams().max_steps
    if config.solver.max_steps != default:
        raise CLIError(
            f"solver.max_steps = {config.solver.max_steps} has no effect on a chain run (it sizes "
            "the output buffer of `sbhl pull`); a chain run is bounded by solver.max_trials and "
            f"its outputs by output_rows: leave solver.max_steps at {default}"
        )


def _failed(out: pathlib.Path, info: dict, err: BaseException, advice: str):
    """Mark the run directory failed, with the reason, and raise RunFailed (exit status 1)."""
    from . import rundir

    reason = f"{type(err).__name__}: {_first_line(err)}"
    info["status"] = "failed"
    info["error"] = reason
    info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    rundir.write_json(out / "run.json", info)
    raise RunFailed(f"the run failed: {reason}; {out}/run.json says so. {advice}") from err


def _first_line(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    return text.splitlines()[0]


def _interrupted(out: pathlib.Path, info: dict, resumable: bool):
    from . import rundir

    info["status"] = "interrupted"
    info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    rundir.write_json(out / "run.json", info)
    then = "the same command with --resume continues it" if resumable else "run it again"
    raise KeyboardInterrupt(f"interrupted; {out}/run.json says so: {then}")


def _log(args, msg):
    if not getattr(args, "quiet", False):
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()


# ---------------------------------------------------------------------------- commands


def cmd_simulate(args, argv):
    from . import rundir, runfile

    config = runfile.build("simulate", args.preset, args.config, args.set).resolved()
    _refuse_unused_max_steps(config)
    seeds = _seeds(args)
    config_toml = runfile.to_toml(config, f"sbhl simulate: resolved config (preset {args.preset})")
    fp = runfile.fingerprint(config_toml, seeds, _version())
    out = _out_dir(args, "simulate")
    old = _prepare(out, args, "simulate", fp, config_toml, {"seeds": seeds})
    if old is not None and old.get("status") == "complete":
        _log(args, f"{out}: already complete; redrawing")
        rundir.report(out, args.kappa, args.window, method=args.method)
        return EXIT.ok

    lengths = [float(config.fibril.length), float(config.fibril.block_length)]
    info = _open_run(
        out, args, argv, "simulate", fp, config_toml, old, {"seeds": seeds, "lengths": lengths}
    )
    _log(args, f"sbhl simulate -> {out}")
    try:
        _simulate_seeds(args, config, seeds, out, info)
    except KeyboardInterrupt:
        _interrupted(out, info, resumable=True)
    except Exception as err:  # noqa: BLE001 - any failure of the run is reported, not traced
        # the checkpoint stays: it is where the run failed, for a look with sb.Checkpoint
        _failed(out, info, err, "Change the config and run again with --overwrite.")
    rundir.report(out, args.kappa, args.window, method=args.method)
    return EXIT.ok


def _simulate_seeds(args, config, seeds, out, info):
    import jax

    from . import rundir
    from .checkpoint import Checkpoint
    from .simulate import simulate

    per_seed = []
    for seed in seeds:
        ck_dir = out / "checkpoint" / f"seed_{seed}"
        done_path = ck_dir / "result.npz"
        if done_path.exists():
            _log(args, f"seed {seed}: finished before, loaded")
            per_seed.append(rundir.load_npz(done_path))
            continue
        ckpt = Checkpoint(ck_dir)
        t0 = time.perf_counter()
        res = simulate(
            config,
            jax.random.PRNGKey(seed),
            chunk_size=args.chunk_size,
            progress=not args.quiet,
            checkpoint=ckpt,
        )
        wall = time.perf_counter() - t0
        if ckpt.resumed["quasistatic"] or ckpt.resumed["dynamic"]:
            _log(args, f"seed {seed}: resumed from checkpoint (chunks {ckpt.chunks})")
        arrays = rundir.result_arrays(res)
        rundir.save_npz(done_path, arrays)
        per_seed.append(arrays)
        info["timings"][str(seed)] = {
            "wall_s": wall,  # the first seed of a process includes compilation
            "resumed": bool(ckpt.resumed["quasistatic"] or ckpt.resumed["dynamic"]),
            "trial_steps": int(arrays["stats.trial_steps"]),
        }
        rundir.write_json(out / "run.json", info)
        _log(args, f"seed {seed}: {wall:.1f} s, {int(arrays['stats.trial_steps'])} trial steps")

    rundir.save_npz(out / "results.npz", rundir.stack(per_seed))
    info["status"] = "complete"
    info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    rundir.write_json(out / "run.json", info)
    shutil.rmtree(out / "checkpoint", ignore_errors=True)


def cmd_pull(args, argv):
    from . import rundir, runfile

    config = runfile.build("pull", args.preset, args.config, args.set)
    seeds = _seeds(args)
    config_toml = runfile.to_toml(config, f"sbhl pull: resolved config (preset {args.preset})")
    fp = runfile.fingerprint(config_toml, seeds, _version())
    out = _out_dir(args, "pull")
    old = _prepare(out, args, "pull", fp, config_toml, {"seeds": seeds})
    info = _open_run(out, args, argv, "pull", fp, config_toml, old, {"seeds": seeds})
    _log(args, f"sbhl pull -> {out}")
    try:
        _pull_seeds(args, config, seeds, out, info)
    except KeyboardInterrupt:
        _interrupted(out, info, resumable=False)
    except Exception as err:  # noqa: BLE001 - any failure of the run is reported, not traced
        _failed(out, info, err, "Change the config and run again with --overwrite.")
    rundir.report(out)
    return EXIT.ok


def _bar(frac: float, width: int = 30) -> str:
    return (
        "[" + "#" * int(width * min(max(frac, 0.0), 1.0)) + " " * (width - int(width * frac)) + "]"
    )


def _pull_seeds(args, config, seeds, out, info):
    import jax

    from . import rundir
    from .population import sample_population
    from .protocol import load_unload
    from .pull import pull

    pp = config.pull
    protocol = load_unload(pp.speed, list(pp.waypoints)) if pp.waypoints else None
    per_seed = []
    started = time.perf_counter()
    for i, seed in enumerate(seeds):
        # one jitted pull per seed: the bar advances by seeds; the first one compiles
        what = "compiling and pulling" if i == 0 else "pulling"
        _progress_line(args, f"{_bar(i / len(seeds))} seed {seed} ({i + 1}/{len(seeds)}): {what}")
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
        info["timings"][str(seed)] = {"wall_s": time.perf_counter() - t0}
        info["timings"][str(seed)]["steps"] = int(res.n_steps)
        per_seed.append(rundir.result_arrays(res))
    _progress_line(
        args,
        f"{_bar(1.0)} {len(seeds)} seed(s) pulled, {sum(t['steps'] for t in info['timings'].values())} "
        f"steps ({time.perf_counter() - started:.1f} s)",
        end=True,
    )
    rundir.save_npz(out / "results.npz", rundir.stack(per_seed))
    info["status"] = "complete"
    info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    rundir.write_json(out / "run.json", info)


def _progress_line(args, text, end=False):
    """One progress line, redrawn in place (\r) on a terminal, one line per update elsewhere."""
    if getattr(args, "quiet", False):
        return
    tty = sys.stderr.isatty()
    sys.stderr.write(("\r" + text + ("\n" if end else "")) if tty else text + "\n")
    sys.stderr.flush()


def _parse_param(text):
    from . import runfile

    name, sep, values = text.partition("=")
    parts = name.strip().split(".")
    if not sep or not values.strip() or not 1 <= len(parts) <= 2:
        raise CLIError(f"--param {text!r}: expected section.key=v1,v2,...")
    vals = [runfile.parse_value(v.strip()) for v in values.split(",")]
    return name.strip(), vals


def cmd_sweep(args, argv):
    from . import rundir, runfile

    if args.workers is not None and args.workers < 1:
        raise CLIError(f"--workers must be a positive integer, got {args.workers}")
    base = runfile.build("simulate", args.preset, args.config, args.set)
    name, values = _parse_param(args.param)
    if name in ("solver.max_steps",):
        raise CLIError(f"--param {name}: has no effect on a chain run (it sizes pull's buffer)")
    seeds = _seeds(args)
    # every value's config is built (and checked) before any run starts
    configs = [
        runfile.apply(
            base, runfile.parse_set(f"{name}={runfile._toml_value(v)}"), f"--param {name}={v}"
        ).resolved()
        for v in values
    ]
    _refuse_unused_max_steps(base)
    if base.max_polymers_per_block is None:
        # one padded width for every value (a sweep over D): one compiled program, not one per
        # value; padded slots carry no polymer and the first polymers of a block stay the same
        width = max(c.slots_per_block for c in configs)
        configs = [dataclasses.replace(c, max_polymers_per_block=width) for c in configs]
    config_toml = runfile.to_toml(
        base.resolved(), f"sbhl sweep: base config (preset {args.preset})"
    )
    fp = runfile.fingerprint(config_toml + f"{name}={values!r}", seeds, _version())
    out = _out_dir(args, "sweep")
    spec = {"seeds": seeds, "param": name, "values": values}
    old = _prepare(out, args, "sweep", fp, config_toml, spec)
    lengths = [[float(c.fibril.length), float(c.fibril.block_length)] for c in configs]
    info = _open_run(out, args, argv, "sweep", fp, config_toml, old, {**spec, "lengths": lengths})
    try:
        _sweep_values(args, name, values, configs, seeds, out, info)
    except KeyboardInterrupt:
        _interrupted(out, info, resumable=True)
    except Exception as err:  # noqa: BLE001 - any failure of the run is reported, not traced
        _failed(
            out,
            info,
            err,
            "The values finished before are kept in values/; change the config and run again "
            "with --overwrite.",
        )
    rundir.report(out, args.kappa, args.window, method=args.method)
    return EXIT.ok


def _sweep_values(args, name, values, configs, seeds, out, info):
    import jax

    from . import rundir
    from .simulate import simulate_ensemble

    (out / "values").mkdir(exist_ok=True)
    keys = jax.numpy.stack([jax.random.PRNGKey(s) for s in seeds])
    for i, (v, cfg) in enumerate(zip(values, configs, strict=True)):
        path = out / "values" / f"{i}.npz"
        if path.exists():
            _log(args, f"{name} = {v}: finished before, kept")
            continue
        _log(args, f"{name} = {v} ({i + 1}/{len(values)}), {len(seeds)} seeds")
        t0 = time.perf_counter()
        res = simulate_ensemble(
            cfg,
            keys,
            chunk_size=args.chunk_size,
            progress=not args.quiet,
            workers=args.workers,
            scheduler=args.scheduler,
        )
        rundir.save_npz(path, rundir.result_arrays(res))
        info["timings"][str(v)] = {"wall_s": time.perf_counter() - t0}
        rundir.write_json(out / "run.json", info)
    info["status"] = "complete"
    info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    rundir.write_json(out / "run.json", info)


def experiments_dir() -> pathlib.Path:
    """experiments/ of the source checkout this package was installed from."""
    here = pathlib.Path(os.environ.get("SBHL_EXPERIMENTS", ""))
    if os.environ.get("SBHL_EXPERIMENTS"):
        return here
    return pathlib.Path(__file__).resolve().parents[1] / "experiments"


def cmd_figure(args, argv):
    exp = experiments_dir()
    if not (exp / "parametric_study.py").exists():
        raise CLIError(
            f"sbhl figure runs the scripts in the repository's experiments/ folder, not found at {exp}: "
            "clone the repository and `pip install -e .` from it (or set SBHL_EXPERIMENTS)"
        )
    names = [n for n in FIGURES if n != "12"] if args.name == "all" else [args.name]
    env = dict(os.environ)
    root = str(exp.parent)
    env["PYTHONPATH"] = root + os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else root
    for n in names:
        script, extra, quick = FIGURES[n]
        folder = FIGURE_DIRS.get(n, f"fig{n}")
        cmd = [
            sys.executable,
            str(exp / script),
            *extra,
            "--out",
            str(pathlib.Path(args.out) / folder),
        ]
        if args.quick:
            cmd += quick
        sys.stderr.write("+ " + " ".join(cmd) + "\n")
        rc = subprocess.call(cmd, env=env)
        if rc != 0:
            raise CLIError(f"figure {n}: {script} exited with status {rc}")
    return EXIT.ok


FIT_FILES = ("run.json", "report.json", "report.md", "overlay.png")


def _prepare_fit_out(out: pathlib.Path, args, remove: bool = False):
    """Refuse an --out that holds anything (a simulate run, an older fit) unless --overwrite;
    with `remove`, delete what a run wrote there (only once the fit has succeeded: bad input
    must leave the old results in place)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise CLIError(f"--out {out} is a file, not a folder")
    if any(out.iterdir()):
        if not args.overwrite:
            raise CLIError(
                f"{out} is not empty (it holds {', '.join(sorted(p.name for p in out.iterdir())[:4])}"
                f"{', ...' if len(list(out.iterdir())) > 4 else ''}); pass --overwrite to replace "
                "what a run wrote there, or choose another --out"
            )
        for name in (*RUN_FILES, *FIT_FILES) if remove else ():
            for path in out.glob(name):
                shutil.rmtree(path) if path.is_dir() else path.unlink()


def _warn(args, msg):
    sys.stderr.write(f"sbhl {args.command}: warning: {msg}\n")
    sys.stderr.flush()


def _load_fit_curves(args):
    """The curves of every file and folder named; a folder's unreadable files are skipped with a
    warning each (or refused with --strict), a named file that cannot be read is refused."""
    from .afm import io as afm_io

    readable = (ValueError, ImportError, OSError)  # the loaders wrap everything else into these
    curves, unreadable = [], []
    for f in args.files:
        p = pathlib.Path(f)
        if not p.exists():
            raise CLIError(f"no such AFM file or folder: {f}")
        if not p.is_dir():
            try:
                curves += afm_io.load_afm(p)
            except readable as err:
                raise CLIError(_first_line(err)) from None
            continue
        files = afm_io.curve_files(p)
        if not files:
            raise CLIError(
                f"{p}: folder holds no curve files (suffixes "
                f"{', '.join(afm_io.TEXT_SUFFIXES + afm_io.VENDOR_SUFFIXES)})"
            )
        for g in files:
            try:
                curves += afm_io.load_afm(g)
            except readable as err:
                if args.strict:
                    raise CLIError(f"{_first_line(err)} (--strict: no file is skipped)") from None
                _warn(args, f"skipped unreadable file: {_first_line(err)}")
                unreadable.append({"file": str(g), "error": _first_line(err)})
    if not curves:
        raise CLIError(
            f"no readable curves in {', '.join(args.files)} ({len(unreadable)} file(s) skipped)"
        )
    return curves, unreadable


def cmd_fit(args, argv):
    import warnings

    import numpy as np

    import sbhl_jax as sb

    from . import rundir
    from .afm import report as afm_report

    out = _out_dir(args, "fit")
    _prepare_fit_out(out, args)
    curves, unreadable = _load_fit_curves(args)
    if args.max_curves is not None:
        curves = curves[: args.max_curves]
    info = {
        "kind": "fit",
        "files": args.files,
        "n_curves": len(curves),
        "unreadable_files": unreadable,
        "status": "running",
        **rundir.provenance(argv),
    }
    options = dict(
        speed=args.speed,
        max_iter=args.max_iter,
        points=args.points,
        start=sb.PolymerParams(formation=False, persistence_length=0.4),
    )
    failed = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            _log(args, f"preprocessing {len(curves)} curves (contact point, baseline, peaks)")
            prepared = sb.afm.prepare_curves(curves).curves
            if not prepared:
                raise CLIError(f"none of the {len(curves)} curves has peaks")
            # at most one fold per curve; a single curve gets no cross-validation
            cv_folds = min(args.cv_folds, len(prepared)) if args.cv_folds else 0
            fit = sb.fit_afm(
                prepared,
                variant=args.variant,
                uncertainty=args.uncertainty,
                n_bootstrap=args.n_bootstrap,
                cv_folds=cv_folds if cv_folds >= 2 else 0,
                seed=args.seed,
                progress=False if args.quiet else (lambda msg: _log(args, msg)),
                **options,
            )
            report = dict(fit.report)
            if args.compare_variants:
                _log(
                    args,
                    "comparing variants: each of them fitted to the rising branches, and the "
                    "per-peak WLC fits (AIC, BIC)",
                )
                table = sb.afm.compare_variants(prepared, **{**options, "points": "branches"})
                report["variant_table"] = [
                    {k: v for k, v in r.items() if k not in ("spread",)} for r in table["rows"]
                ]
            fit = dataclasses.replace(fit, report=report)
        except ValueError as err:  # curves the fit cannot use (no peaks, ...): bad input
            if isinstance(err, np.linalg.LinAlgError):  # a ValueError too: a singular Hessian
                failed = err
            else:
                raise CLIError(_first_line(err)) from None
        except KeyboardInterrupt:
            raise
        except Exception as err:  # noqa: BLE001 - a failed fit is reported, not traced
            failed = err
        if failed is not None:
            _prepare_fit_out(out, args, remove=True)
            out.mkdir(parents=True, exist_ok=True)
            _failed(out, info, failed, "Check the curves (sb.load_afm, afm.preprocess).")
    for w in caught:  # one line each, without the source line Python would print
        if "did not converge" not in str(w.message) and "max_iter" not in str(w.message):
            _warn(args, str(w.message))
    report = fit.report
    report["n_unreadable"] = len(unreadable)
    report["unreadable_files"] = unreadable
    _prepare_fit_out(out, args, remove=True)
    out.mkdir(parents=True, exist_ok=True)
    afm_report.save_report(report, out)
    afm_report.plot_overlay(fit, path=out / "overlay.png")
    info["status"] = "complete" if report["converged"] else "not_converged"
    info["converged"] = bool(report["converged"])
    info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    rundir.write_json(out / "run.json", info)
    print(afm_report.report_markdown(report))
    _log(args, f"sbhl fit -> {out} (report.md, report.json, overlay.png, run.json)")
    if not report["converged"]:
        _warn(
            args,
            f"the fit did not converge ({report.get('result', 'max_iter reached')}; --max-iter "
            f"{args.max_iter}): the values are where it stopped, uncertainties unavailable; "
            f"exit status {int(EXIT.not_converged)}",
        )
        return EXIT.not_converged
    return EXIT.ok


def cmd_cohesive(args, argv):
    bad = [d for d in args.densities if not (math.isfinite(d) and d > 0)]
    if bad:
        raise CLIError(f"--densities must be finite and > 0 (1/nm), got {bad[0]}")
    if args.n_bonds < 0:
        raise CLIError(f"--n-bonds must be >= 0, got {args.n_bonds}")
    if not (math.isfinite(args.mineralization) and 0.0 <= args.mineralization <= 1.0):
        raise CLIError(f"--mineralization must lie in [0, 1], got {args.mineralization}")
    if args.n_blocks < 2:
        raise CLIError(f"--n-blocks must be >= 2, got {args.n_blocks}")
    if args.workers is not None and args.workers < 1:
        raise CLIError(f"--workers must be a positive integer, got {args.workers}")
    import csv
    import json

    from . import cohesive, plotting, runcache
    from .parallel import enable_compilation_cache

    enable_compilation_cache()
    out = pathlib.Path(args.out)
    cache = pathlib.Path(args.cache) if args.cache else out.parent / "cache"
    configs = {
        d: cohesive.study_config(d, args.n_bonds, args.mineralization, args.n_blocks)
        for d in args.densities
    }
    runs = [(c, seed) for c in configs.values() for seed in range(args.seeds)]
    runcache.ensure_runs(
        cache, runs, workers=args.workers, log=(lambda m: None) if args.quiet else _stderr
    )
    out.mkdir(parents=True, exist_ok=True)
    curves, fits = {}, {}
    for d, c in configs.items():
        stored = [runcache.load_run(cache, c, seed) for seed in range(args.seeds)]
        curves[d] = cohesive.traction_slip(stored)
        fits[d] = cohesive.fit_bilinear(curves[d]["slip"], curves[d]["mean"])
    with (out / "cohesive_curves.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "density_per_nm",
                "slip_nm",
                "traction_mean_pN_per_nm",
                "traction_std",
                "traction_min",
                "traction_max",
            ]
        )
        for d, cv in curves.items():
            for row in zip(cv["slip"], cv["mean"], cv["std"], cv["min"], cv["max"], strict=True):
                w.writerow([d, *(f"{x:.6g}" for x in row)])
    with (out / "cohesive_fit.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            ["density_per_nm", *(f"{k}_{cohesive.FIT_UNITS[k]}" for k in cohesive.FIT_FIELDS)]
        )
        for d, f in fits.items():
            w.writerow([d, *(f"{f[k]:.6g}" for k in cohesive.FIT_FIELDS)])
    (out / "cohesive.json").write_text(
        json.dumps(
            {
                "law": "bilinear: T = T_max δ/δ_0 to δ_0, then linear to 0 at δ_f; G = T_max δ_f / 2",
                "units": cohesive.FIT_UNITS,
                "seeds": args.seeds,
                "n_bonds": args.n_bonds,
                "mineralization": args.mineralization,
                "n_blocks": args.n_blocks,
                "fits": {str(d): f for d, f in fits.items()},
            },
            indent=2,
        )
    )
    fig, ax = plotting.figure(1, 1, figsize=(6, 4))
    for d, cv in curves.items():
        (line,) = ax.plot(cv["slip"], cv["mean"], lw=1.0, label=f"D = {d:g}/nm")
        ax.fill_between(cv["slip"], cv["min"], cv["max"], color=line.get_color(), alpha=0.2)
        f = fits[d]
        law = cohesive.bilinear(
            cv["slip"], f["peak_traction"], f["slip_at_peak"], f["slip_at_failure"]
        )
        ax.plot(cv["slip"], law, "--", lw=0.8, color=line.get_color())
    ax.set_xlabel("slip: edge displacement u0 (nm)")
    ax.set_ylabel("traction f_avg (pN/nm)")
    ax.set_title(f"mean, seed range (band), bilinear fit (dashed); {args.seeds} seeds", fontsize=8)
    ax.legend(frameon=False, fontsize=7)
    png = plotting.save(fig, out / "cohesive.png")
    if not args.quiet:
        for d, f in fits.items():
            _stderr(
                f"D = {d:g}/nm: T_max {f['peak_traction']:.4g} pN/nm at {f['slip_at_peak']:.4g} nm, "
                f"failure at {f['slip_at_failure']:.4g} nm, G {f['fracture_energy']:.4g} pN·nm/nm "
                f"(curve {f['curve_energy']:.4g}), rms residual {f['rms_residual']:.3g} pN/nm"
            )
    print(f"wrote {out / 'cohesive_curves.csv'}, {out / 'cohesive_fit.csv'}, {png}")
    return EXIT.ok


def _stderr(msg):
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


def cmd_report(args, argv):
    from . import rundir

    rundir.report(args.run_dir, args.kappa, args.window, method=args.method)
    return EXIT.ok


COMMANDS = {
    "simulate": cmd_simulate,
    "pull": cmd_pull,
    "sweep": cmd_sweep,
    "figure": cmd_figure,
    "cohesive": cmd_cohesive,
    "fit": cmd_fit,
    "report": cmd_report,
}


def main(argv=None) -> int:
    """Entry point of `sbhl`; returns the exit status (`EXIT`: 2 for bad input, with a message)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)  # the Bell rates overflow float32
    from .parallel import enable_compilation_cache

    enable_compilation_cache()  # repeated sbhl calls load their compiled programs
    from .checkpoint import CheckpointMismatch
    from .rundir import FailedRunError, RunDirError
    from .runfile import ConfigError

    def error(msg):
        sys.stderr.write(f"sbhl {args.command}: error: {msg}\n")

    try:
        check_args(args)
        return int(COMMANDS[args.command](args, argv))
    except FailedRunError as err:  # `sbhl report` of a run that failed: says what failed
        error(err)
        return int(EXIT.failed)
    except (CLIError, ConfigError, CheckpointMismatch, RunDirError) as err:
        error(err)
        return int(EXIT.bad_input)
    except RunFailed as err:
        error(err)
        return int(EXIT.failed)
    except KeyboardInterrupt as err:
        error(str(err) or "interrupted")
        return int(EXIT.interrupted)
    except BrokenPipeError:  # `sbhl report DIR | head`: the reader left, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # Python docs' recipe
        return int(EXIT.ok)
    except Exception as err:
        # a bug, not bad input: one line by default; SBHL_TRACEBACK=1 shows where
        if os.environ.get("SBHL_TRACEBACK") == "1":
            raise
        error(
            f"internal error: {type(err).__name__}: {_first_line(err)} (set SBHL_TRACEBACK=1 "
            "for the traceback, and please report it)"
        )
        return int(EXIT.failed)


if __name__ == "__main__":
    sys.exit(main())
