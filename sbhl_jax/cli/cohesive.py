"""`sbhl cohesive`: the interface's traction-slip law per density, and a fitted bilinear law."""

from __future__ import annotations

import csv
import json
import math
import pathlib

from ..runs import runcache
from ..study import cohesive, plotting
from .common import EXIT, CLIError, add_command
from .lifecycle import check_writable, log, stderr

EXAMPLES = """examples:
  sbhl cohesive --out results/cohesive                  # D = 5..25/nm, 8 seeds, paper scale (~15 min)
  sbhl cohesive --densities 10 25 --seeds 2 --n-blocks 20 --out results/cohesive_quick
"""

CURVE_COLUMNS = (
    *("density_per_nm", "slip_nm", "traction_mean_pN_per_nm"),
    *("traction_std", "traction_min", "traction_max"),
)


def add_parser(sub):
    p = add_command(
        sub,
        "cohesive",
        "the interface's traction-slip law per density, and a fitted bilinear law",
        EXAMPLES,
    )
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


def check_args(args) -> None:
    """The options of `sbhl cohesive`, checked before any work (CLIError: exit status 2)."""
    bad = [d for d in args.densities if not (math.isfinite(d) and d > 0)]
    if bad:
        raise CLIError(f"--densities must be finite and > 0 (1/nm), got {bad[0]}")
    if args.n_bonds < 0:
        raise CLIError(f"--n-bonds must be >= 0, got {args.n_bonds}")
    if not (math.isfinite(args.mineralization) and 0.0 <= args.mineralization <= 1.0):
        raise CLIError(f"--mineralization must lie in [0, 1], got {args.mineralization}")
    if args.n_blocks < 2:
        raise CLIError(f"--n-blocks must be >= 2, got {args.n_blocks}")


def run(args, argv):
    # the outputs are rewritten on every call (no --overwrite): only a path that cannot be
    # written is refused, before any run
    out = pathlib.Path(args.out)
    cache = pathlib.Path(args.cache) if args.cache else out.parent / "cache"
    check_writable(out)
    check_writable(cache)
    configs = {
        d: cohesive.study_config(d, args.n_bonds, args.mineralization, args.n_blocks)
        for d in args.densities
    }
    runs = [(c, seed) for c in configs.values() for seed in range(args.seeds)]
    runcache.ensure_runs(
        cache, runs, workers=args.workers, log=(lambda m: None) if args.quiet else stderr
    )
    out.mkdir(parents=True, exist_ok=True)
    curves, fits = {}, {}
    for d, c in configs.items():
        stored = [runcache.load_run(cache, c, seed) for seed in range(args.seeds)]
        curves[d] = cohesive.traction_slip(stored)
        fits[d] = cohesive.fit_bilinear(curves[d]["slip"], curves[d]["mean"])
    _write_tables(out, args, curves, fits)
    png = _plot(out, args, curves, fits)
    for d, f in fits.items():
        log(
            args,
            f"D = {d:g}/nm: T_max {f['peak_traction']:.4g} pN/nm at {f['slip_at_peak']:.4g} nm, "
            f"failure at {f['slip_at_failure']:.4g} nm, G {f['fracture_energy']:.4g} pN·nm/nm "
            f"(curve {f['curve_energy']:.4g}), rms residual {f['rms_residual']:.3g} pN/nm",
        )
    print(f"wrote {out / 'cohesive_curves.csv'}, {out / 'cohesive_fit.csv'}, {png}")
    return EXIT.ok


def _write_tables(out, args, curves, fits):
    """cohesive_curves.csv, cohesive_fit.csv and cohesive.json."""
    with (out / "cohesive_curves.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CURVE_COLUMNS)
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


def _plot(out, args, curves, fits):
    """cohesive.png: each density's mean curve, its seed range and its bilinear fit."""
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
    return plotting.save(fig, out / "cohesive.png")
