"""Do the crack metrics stand still when their own knobs turn?

    python experiments/metric_robustness.py [--cache results/cache] [--seeds 8]

At paper scale (the Fig. 6 case, D = 25/nm, N = 8, φ = 1, and the other studies'
cases from the cache), the critical length and stable speed of the breakpoint
method for min_points = 3, 5, 10 and scan resolutions 4, 8, 16 per block, next to
the running-speed rule for window = 1, 3, 5 and κ = 2, 3, 4; and, as a check
rather than a setting, the breakpoint fit on the history cut at 90 % and 75 % of
the chain (the method fits all of it). Prints the 8-seed
means and the largest relative move of each method's means over its settings.
"""

import argparse
import itertools
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.runs import runcache  # noqa: E402
from sbhl_jax.study import metrics  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
import parametric_study as ps  # noqa: E402

CASES = {
    "Fig. 6 case (D 25, N 8)": (6, 8),
    "D 25, N 0": (6, 0),
    "D 15, N 8": (8, 15.0),
    "D 10, N 8": (8, 10.0),
    "D 10, N 8, φ 0": (10, 0.0),
}


def breakpoint_metrics(res, min_points, resolution, upto=1.0):
    c, t = metrics.block_arrivals(res.block_detach_time, res.block_length)
    keep = c <= upto * c[-1] + 1e-9
    c, t = c[keep], t[keep]
    c_b, _, speed, after = metrics.two_segment_fit(c, t, min_points, resolution)
    crit = float(c[c <= c_b + 1e-9][-1])
    return crit, speed


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--cache", default="results/cache")
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args(argv)
    print("| case | method | settings | critical length (nm) | stable speed (µm/s) |")
    print("|---|---|---|---|---|")
    spans = {}
    for name, (fig, value) in CASES.items():
        cfg = ps.config_for(ps.STUDIES[fig], value, 100)
        runs = [runcache.load_run(args.cache, cfg, s) for s in range(args.seeds)]
        if any(r is None for r in runs):
            print(f"| {name} | (not in the cache) | | | |")
            continue
        for method, settings in (
            ("breakpoint", list(itertools.product((3, 5, 10), (4, 8, 16)))),
            ("runaway", list(itertools.product((1, 3, 5), (2.0, 3.0, 4.0)))),
        ):
            crit, speed = [], []
            for a, b in settings:
                if method == "breakpoint":
                    vals = [breakpoint_metrics(r, a, b) for r in runs]
                else:
                    ms = [sb.crack_metrics(r, kappa=b, window=a, method="runaway") for r in runs]
                    vals = [(m["critical_length"], m["stable_speed"]) for m in ms]
                c_mean, v_mean = np.mean(vals, axis=0)
                crit.append(c_mean)
                speed.append(v_mean)
                label = (
                    f"min_points {a}, resolution {b}"
                    if method == "breakpoint"
                    else f"window {a}, κ {b:g}"
                )
                print(f"| {name} | {method} | {label} | {c_mean:.0f} | {v_mean * 1e-3:.1f} |")
            span_c = (max(crit) - min(crit)) / np.median(crit)
            span_v = (max(speed) - min(speed)) / np.median(speed)
            spans[(name, method)] = (span_c, span_v)
        # not a setting but a check: the history cut short (the fit uses all of it)
        for upto in (0.9, 0.75):
            vals = [breakpoint_metrics(r, 3, 8, upto) for r in runs]
            c_mean, v_mean = np.mean(vals, axis=0)
            print(
                f"| {name} | breakpoint | history to {100 * upto:.0f} % of the chain | {c_mean:.0f} | {v_mean * 1e-3:.1f} |"
            )
    print("\n| case | method | critical length: largest move | stable speed: largest move |")
    print("|---|---|---|---|")
    for (name, method), (sc, sv) in spans.items():
        print(f"| {name} | {method} | {100 * sc:.1f} % | {100 * sv:.1f} % |")


if __name__ == "__main__":
    main()
