"""`sbhl report`: the metrics and figures of a run folder again, from what it stored."""

from __future__ import annotations

from ..study import rundir
from .common import EXIT, add_command, add_metric_args

EXAMPLES = """examples:
  sbhl report runs/fig6         # metrics.json and the PNGs again, from results.npz
  sbhl report runs/fig6 --kappa 2 --window 3
"""


def add_parser(sub):
    p = add_command(
        sub, "report", "recompute metrics and redraw the figures of a run directory", EXAMPLES
    )
    p.add_argument("run_dir")
    add_metric_args(p)


def run(args, argv):
    rundir.report(args.run_dir, args.kappa, args.window, method=args.method)
    return EXIT.ok
