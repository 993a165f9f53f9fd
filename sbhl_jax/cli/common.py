"""What every command of `sbhl` shares: exit statuses, errors, common options and checks."""

from __future__ import annotations

import argparse
import enum
import math

from .._version import __version__
from ..params import SolverParams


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


def first_line(err: BaseException) -> str:
    text = str(err).strip() or type(err).__name__
    return text.splitlines()[0]


def version() -> str:
    return __version__


def add_command(sub, name: str, help_: str, examples: str) -> argparse.ArgumentParser:
    """One subcommand's parser: its help, and its examples below the options."""
    return sub.add_parser(
        name,
        help=help_,
        description=help_,
        epilog=examples,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def add_config_args(p, kind):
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


def add_metric_args(p):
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


def check_args(args) -> None:
    """The options several commands share, checked before any work (CLIError: exit status 2);
    a command's own options are checked by its module's `check_args`."""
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
    if a.get("workers") is not None and args.workers < 1:
        raise CLIError(f"--workers must be a positive integer, got {args.workers}")


def seed_list(args) -> list[int]:
    return list(range(args.first_seed, args.first_seed + args.seeds))


def refuse_unused_max_steps(config):
    """solver.max_steps sizes the output buffer of `pull` only: on a chain run it would do
    nothing, silently. Refused, so that nobody believes it bounds the run."""
    default = SolverParams().max_steps
    if config.solver.max_steps != default:
        raise CLIError(
            f"solver.max_steps = {config.solver.max_steps} has no effect on a chain run (it sizes "
            "the output buffer of `sbhl pull`); a chain run is bounded by solver.max_trials and "
            f"its outputs by output_rows: leave solver.max_steps at {default}"
        )
