"""`sbhl figure`: a paper figure, reproduced by running its script in experiments/."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

from .common import EXIT, CLIError, add_command
from .lifecycle import check_writable

EXAMPLES = """examples:
  sbhl figure 4                 # paper Fig. 4 into results/fig4
  sbhl figure 9 --quick         # Fig. 9 on 20 blocks and 2 seeds
  sbhl figure all --quick --out results/quick
"""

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


def add_parser(sub):
    p = add_command(
        sub, "figure", "reproduce a paper figure by running its script in experiments/", EXAMPLES
    )
    p.add_argument(
        "name",
        choices=[*FIGURES, "all"],
        help="figure number (4-12), L (chain-length study), A2.1, or all",
    )
    p.add_argument("--out", default="results", help="parent folder (default: results)")
    p.add_argument("--quick", action="store_true", help="reduced sizes where the script has them")


def experiments_dir() -> pathlib.Path:
    """experiments/ of the source checkout this package was installed from."""
    if os.environ.get("SBHL_EXPERIMENTS"):
        return pathlib.Path(os.environ["SBHL_EXPERIMENTS"])
    return pathlib.Path(__file__).resolve().parents[2] / "experiments"


def run(args, argv):
    # the scripts write a folder each below --out, and overwrite what they wrote before
    check_writable(pathlib.Path(args.out))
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
