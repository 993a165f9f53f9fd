"""`sbhl fit`: polymer parameters fitted to AFM force curves, with a report in --out."""

from __future__ import annotations

import dataclasses
import math
import pathlib
import warnings

import numpy as np

from ..afm import VARIANTS, compare_variants, fit_afm, load_afm, prepare_curves
from ..afm import report as afm_report  # through the module: tests replace plot_overlay there
from ..afm.fit import DEFAULT_VARIANT, END_BOND_CHOICES, UNCERTAINTY_METHODS
from ..afm.io import (
    TEXT_SUFFIXES,
    VENDOR_SUFFIXES,
    curve_files,
    drop_duplicate_measurements,
    read_twice,
)
from ..afm.problem import HETEROGENEOUS
from ..params import KINETICS, PolymerParams
from ..study import rundir
from .common import EXIT, CLIError, add_command, first_line
from .lifecycle import RUN_FILES, RunFolder, clear, log, warn

EXAMPLES = """examples (public curves: git clone https://github.com/galvanetto/Fodis ../Fodis,
Apache-2.0; the README's "AFM force curves" says more):
  sbhl fit "../Fodis/Datasets/TXT universal import files/104_CNGA1_selected.txt" --max-curves 8 --out runs/fit
  sbhl fit "../Fodis/Datasets/JPK example files/jpk-force" --out runs/jpk   # a folder (--strict)
  sbhl fit my_curve.csv --speed 1000 --out runs/mine --overwrite
  sbhl fit slow.csv fast.csv --speed 100,10000 --out runs/two   # a speed per file

exit status: 0 converged, 2 bad input, 3 not converged (uncertainties unavailable), 1 failed
"""

#: The choices of --variant, --uncertainty, --points and --kinetics (the library's own).
FIT_VARIANTS = tuple(VARIANTS)
FIT_KINETICS = KINETICS
FIT_UNCERTAINTY = tuple(UNCERTAINTY_METHODS)
FIT_POINTS = ("curve", "branches")

#: What a fit writes into --out, besides `RUN_FILES`.
FIT_FILES = ("run.json", "report.json", "report.md", "overlay.png")


def add_parser(sub):
    p = add_command(sub, "fit", "fit polymer parameters to AFM force curves", EXAMPLES)
    p.add_argument("files", nargs="+", help="AFM curve files or folders (sb.load_afm)")
    p.add_argument("--out", default=None, help="run directory (default: runs/fit-<time>)")
    p.add_argument(
        "--speed",
        default="500",
        help="nm/s where a file does not say: one value, or one per FILE in their order, "
        "comma-separated (a folder's curves take its value; default 500)",
    )
    p.add_argument("--max-curves", type=int, default=None, help="fit the first N curves only")
    p.add_argument(
        "--max-iter",
        type=int,
        default=500,
        help="optimiser iterations per stage (Newton trial steps)",
    )
    _add_model_args(p)
    p.add_argument("--overwrite", action="store_true", help="replace what is already in --out")
    p.add_argument(
        "--strict",
        action="store_true",
        help="fail on an unreadable file in a folder, or on a measurement read twice (a JPK "
        "text export beside its .jpk-force; default: skip it with a warning)",
    )
    p.add_argument("--quiet", action="store_true", help="no stage messages, no progress bar")


def _add_model_args(p):
    # the choices are checked by `check_args`, not argparse: a one-line error, exit status 2
    p.add_argument(
        "--variant",
        metavar="{" + ",".join(FIT_VARIANTS) + "}",
        default=DEFAULT_VARIANT,
        help="model: one b (shared), a force offset per curve, b per curve about a fitted "
        f"log-normal population (hierarchical), or both (default {DEFAULT_VARIANT}: the "
        "variant real curves prefer by AIC and BIC)",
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
    p.add_argument(
        "--kinetics",
        metavar="{" + ",".join(FIT_KINETICS) + "}",
        default="bell",
        help="rate law of the bonds: Bell's (default) or Dudko-Hummer-Szabo's, which adds the "
        "barriers ΔG of the sacrificial and end bonds (kT) to the fitted globals",
    )
    p.add_argument(
        "--heterogeneity",
        default="",
        metavar="NAMES",
        help="rate prefactors fitted per curve about a fitted log-normal population, "
        f"comma-separated: {', '.join(HETEROGENEOUS)} (default none: one value for all curves)",
    )
    p.add_argument(
        "--end-bond",
        metavar="{" + ",".join(END_BOND_CHOICES) + "}",
        default="after_loops",
        help="what the detachment's likelihood is conditioned on: after_loops (default; the "
        "curves show every loop first, so the end bond's survival counts from the last loop "
        "on) or whole_curve (its survival over the whole curve; biased on such curves)",
    )
    p.add_argument(
        "--nu",
        type=float,
        default=None,
        help="shape of the DHS barrier, held: 0.5 (cusp) or 0.6667 (linear-cubic); "
        "with --kinetics dhs only (default 0.5)",
    )


def check_args(args) -> None:
    """The options of `sbhl fit`, checked before any work (CLIError: exit status 2)."""
    args.speeds = _speeds(args.speed, len(args.files))
    if args.max_iter < 0:
        raise CLIError(f"--max-iter must be >= 0, got {args.max_iter}")
    if args.max_curves is not None and args.max_curves < 1:
        raise CLIError(f"--max-curves must be >= 1, got {args.max_curves}")
    a = vars(args)
    for name, choices in (
        ("variant", FIT_VARIANTS),
        ("uncertainty", FIT_UNCERTAINTY),
        ("points", FIT_POINTS),
        ("kinetics", FIT_KINETICS),
        ("end_bond", END_BOND_CHOICES),
    ):
        if a[name] not in choices:
            flag = name.replace("_", "-")
            raise CLIError(f"--{flag} must be one of {', '.join(choices)}, got {a[name]!r}")
    if args.n_bootstrap < 2:
        raise CLIError(f"--n-bootstrap must be >= 2, got {args.n_bootstrap}")
    if args.cv_folds == 1 or args.cv_folds < 0:
        raise CLIError(f"--cv-folds must be 0 (off) or >= 2, got {args.cv_folds}")
    if args.seed < 0:
        raise CLIError(f"--seed must be >= 0, got {args.seed}")
    if args.nu is not None and args.kinetics != "dhs":
        raise CLIError("--nu is the DHS barrier's shape: give it with --kinetics dhs")
    if args.kinetics == "dhs" and args.nu is None:
        args.nu = 0.5
    args.heterogeneity = tuple(n.strip() for n in args.heterogeneity.split(",") if n.strip())
    for name in args.heterogeneity:
        if name not in HETEROGENEOUS:
            raise CLIError(
                f"--heterogeneity names {', '.join(HETEROGENEOUS)}, comma-separated; got {name!r}"
            )
    if len(set(args.heterogeneity)) != len(args.heterogeneity):
        raise CLIError(f"--heterogeneity names a parameter twice: {','.join(args.heterogeneity)}")
    if args.nu is not None and not 0.0 < args.nu < 1.0:
        raise CLIError(f"--nu must lie in (0, 1) (1 is Bell's law: --kinetics bell), got {args.nu}")


def _speeds(text, n_files: int) -> list[float]:
    """The --speed of each FILE (nm/s): one value for all, or one per FILE."""
    try:
        speeds = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise CLIError(
            f"--speed must be a number or one per FILE, comma-separated, got {text!r}"
        ) from None
    for v in speeds:
        if not (math.isfinite(v) and v > 0):
            raise CLIError(f"--speed must be finite and > 0 nm/s, got {v}")
    if len(speeds) not in (1, n_files):
        raise CLIError(
            f"--speed gives {len(speeds)} speeds for {n_files} FILEs: give one, or one per FILE"
        )
    return speeds * n_files if len(speeds) == 1 else speeds


def _with_speed(curves, speed: float):
    """`curves`, each with `speed` (nm/s) where its file did not say one."""
    return [c if c.speed is not None else dataclasses.replace(c, speed=speed) for c in curves]


def _load_curves(args):
    """The curves of every file and folder named; a folder's unreadable files are skipped with a
    warning each (or refused with --strict), a named file that cannot be read is refused."""
    readable = (ValueError, ImportError, OSError)  # the loaders wrap everything else into these
    curves, unreadable = [], []
    for f, speed in zip(args.files, args.speeds, strict=True):
        p = pathlib.Path(f)
        if not p.exists():
            raise CLIError(f"no such AFM file or folder: {f}")
        if not p.is_dir():
            try:
                curves += _with_speed(load_afm(p, duplicates="keep"), speed)
            except readable as err:
                raise CLIError(first_line(err)) from None
            continue
        files = curve_files(p)
        if not files:
            raise CLIError(
                f"{p}: folder holds no curve files (suffixes "
                f"{', '.join(TEXT_SUFFIXES + VENDOR_SUFFIXES)})"
            )
        for g in files:
            try:
                curves += _with_speed(load_afm(g, duplicates="keep"), speed)
            except readable as err:
                if args.strict:
                    raise CLIError(f"{first_line(err)} (--strict: no file is skipped)") from None
                warn(args, f"skipped unreadable file: {first_line(err)}")
                unreadable.append({"file": str(g), "error": first_line(err)})
    if not curves:
        raise CLIError(
            f"no readable curves in {', '.join(args.files)} ({len(unreadable)} file(s) skipped)"
        )
    # one measurement saved in two formats (a JPK text export and its .jpk-force) is one curve
    curves, duplicates = drop_duplicate_measurements(curves)
    for d in duplicates:
        if args.strict:
            raise CLIError(f"{read_twice(d)} (--strict: each measurement once)")
        warn(args, f"{read_twice(d)}: kept once")
    return curves, unreadable, duplicates


def _fit(args, curves):
    """The fit of `curves` with the options of `args` (and the variant table with
    --compare-variants). ValueError: curves the fit cannot use."""
    options = dict(
        speed=args.speeds[0],  # every curve has its own by now
        max_iter=args.max_iter,
        points=args.points,
        heterogeneity=args.heterogeneity,
        end_bond=args.end_bond,
        start=PolymerParams(
            formation=False,
            persistence_length=0.4,
            kinetics=args.kinetics,
            nu=1.0 if args.nu is None else args.nu,
        ),
    )
    log(args, f"preprocessing {len(curves)} curves (contact point, baseline, peaks)")
    prepared = prepare_curves(curves).curves
    if not prepared:
        raise CLIError(f"none of the {len(curves)} curves has peaks")
    # at most one fold per curve; a single curve gets no cross-validation
    cv_folds = min(args.cv_folds, len(prepared)) if args.cv_folds else 0
    fit = fit_afm(
        prepared,
        variant=args.variant,
        uncertainty=args.uncertainty,
        n_bootstrap=args.n_bootstrap,
        cv_folds=cv_folds if cv_folds >= 2 else 0,
        seed=args.seed,
        progress=False if args.quiet else (lambda msg: log(args, msg)),
        **options,
    )
    report = dict(fit.report)
    if args.compare_variants:
        log(
            args,
            "comparing variants: each of them fitted to the rising branches, and the "
            "per-peak WLC fits (AIC, BIC)",
        )
        table = compare_variants(prepared, **{**options, "points": "branches"})
        report["variant_table"] = [
            {k: v for k, v in r.items() if k not in ("spread",)} for r in table["rows"]
        ]
    return dataclasses.replace(fit, report=report)


def _fit_recorded(args, curves, folder: RunFolder):
    """`_fit`, its warnings shown one line each; a failed fit marks the folder failed
    (RunFailed), curves it cannot use are bad input (CLIError)."""
    failed = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            fit = _fit(args, curves)
        except ValueError as err:  # curves the fit cannot use (no peaks, ...): bad input
            if isinstance(err, np.linalg.LinAlgError):  # a ValueError too: a singular Hessian
                failed = err
            else:
                raise CLIError(first_line(err)) from None
        except KeyboardInterrupt:
            raise
        except Exception as err:  # noqa: BLE001 - a failed fit is reported, not traced
            failed = err
        if failed is not None:
            _replace_contents(folder)
            folder.fail(failed, "Check the curves (sb.load_afm, afm.preprocess).")
    for w in caught:  # one line each, without the source line Python would print
        if "did not converge" not in str(w.message) and "max_iter" not in str(w.message):
            warn(args, str(w.message))
    return fit


def _replace_contents(folder: RunFolder):
    """Only once the fit has ended: bad input must leave an older run's files in place."""
    clear(folder.out, (*RUN_FILES, *FIT_FILES))
    folder.out.mkdir(parents=True, exist_ok=True)


def run(args, argv):
    folder = RunFolder.checked(args, "fit", describe_run=False)
    out = folder.out
    curves, unreadable, duplicates = _load_curves(args)
    if args.max_curves is not None:
        curves = curves[: args.max_curves]
    folder.info = {
        "kind": "fit",
        "files": args.files,
        "n_curves": len(curves),
        "unreadable_files": unreadable,
        "duplicate_measurements": duplicates,
        "status": "running",
        **rundir.provenance(argv),
    }
    fit = _fit_recorded(args, curves, folder)
    report = fit.report
    report["n_unreadable"] = len(unreadable)
    report["unreadable_files"] = unreadable
    report["n_duplicate_measurements"] = len(duplicates)
    report["duplicate_measurements"] = duplicates
    _replace_contents(folder)
    afm_report.save_report(report, out)
    afm_report.plot_overlay(fit, path=out / "overlay.png")
    folder.info["converged"] = bool(report["converged"])
    folder.finish("complete" if report["converged"] else "not_converged")
    print(afm_report.report_markdown(report))
    log(args, f"sbhl fit -> {out} (report.md, report.json, overlay.png, run.json)")
    if not report["converged"]:
        warn(
            args,
            f"the fit did not converge ({report.get('result', 'max_iter reached')}; --max-iter "
            f"{args.max_iter}): the values are where it stopped, uncertainties unavailable; "
            f"exit status {int(EXIT.not_converged)}",
        )
        return EXIT.not_converged
    return EXIT.ok
