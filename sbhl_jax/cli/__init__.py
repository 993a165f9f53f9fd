"""The `sbhl` command line: simulate, pull, sweep, figure, cohesive, fit, report.

One module per command (`add_parser`, `run`, and `check_args` where it has options of its
own); `lifecycle` is the run folder they write (`--out`, `--overwrite`, `--resume`, run.json),
`common` what they share otherwise. Every run writes a run directory (`rundir.py`);
`sbhl report` redraws it without re-running. `sbhl simulate` checkpoints every chunk and
continues a killed run with `--resume` (`checkpoint.py`).
"""

from __future__ import annotations

import argparse
import os
import sys

import jax

from ..runs.checkpoint import CheckpointMismatch
from ..runs.host import enable_compilation_cache
from ..runs.runfile import ConfigError
from ..study.rundir import FailedRunError, RunDirError
from . import cohesive, figure, fit, pull, report, simulate, sweep
from .common import EXIT as EXIT
from .common import CLIError as CLIError
from .common import RunFailed as RunFailed
from .common import check_args, first_line

#: Command name -> its module, in the order `sbhl --help` lists them.
COMMANDS = {
    "simulate": simulate,
    "pull": pull,
    "sweep": sweep,
    "figure": figure,
    "fit": fit,
    "cohesive": cohesive,
    "report": report,
}

#: Each command's examples, shown below its options in `sbhl COMMAND --help`.
EXAMPLES = {name: module.EXAMPLES for name, module in COMMANDS.items()}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="sbhl",
        description="sbhl-jax: a collagen fibril sliding on polymers with sacrificial bonds and "
        "hidden length (Wang & Elbanna). Units: nm, pN, s.",
        epilog="run `sbhl COMMAND --help` for each command's options and examples",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS.values():
        module.add_parser(sub)
    return ap


def _run(args, argv) -> int:
    check_args(args)
    module = COMMANDS[args.command]
    if hasattr(module, "check_args"):
        module.check_args(args)
    return int(module.run(args, argv))


def main(argv=None) -> int:
    """Entry point of `sbhl`; returns the exit status (`EXIT`: 2 for bad input, with a message)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # the Bell rates overflow float32
    enable_compilation_cache()  # repeated sbhl calls load their compiled programs

    def error(msg):
        sys.stderr.write(f"sbhl {args.command}: error: {msg}\n")

    try:
        return _run(args, argv)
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
            f"internal error: {type(err).__name__}: {first_line(err)} (set SBHL_TRACEBACK=1 "
            "for the traceback, and please report it)"
        )
        return int(EXIT.failed)
