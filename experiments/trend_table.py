"""The T1-T5 table (SPEC 10) from the parametric studies' metrics.

    python experiments/trend_table.py [--results results]

Reads results/fig{6,7,8,9,10}/figN_metrics.json (written by parametric_study.py)
and prints, per trend, the measured means ± std over seeds next to what the
paper reports, in Markdown.
"""

import argparse
import json
import pathlib

import numpy as np


def load(root, fig):
    path = pathlib.Path(root) / f"fig{fig}" / f"fig{fig}_metrics.json"
    if not path.exists():
        return None
    return json.loads(path.read_text())


def _fmt(x, digits):
    return np.format_float_positional(x, precision=digits, unique=False, fractional=False, trim="-")


def cell(m, value, key, scale=1.0, digits=3):
    d = m["metrics"][value][key]
    return f"{_fmt(d['mean'] * scale, digits)} ± {_fmt(d['std'] * scale, digits - 1)}"


def rows_for(m, keys):
    out = []
    for value in m["metrics"]:
        out.append([value] + [cell(m, value, k, s, dg) for k, s, dg in keys])
    return out


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--results", default="results")
    args = ap.parse_args(argv)
    speed = ("stable_speed", 1e-3, 3)
    crit = ("critical_length", 1.0, 3)
    sections = [
        (
            6,
            "T1 (D = 25/nm, φ = 1): N raises the critical size 510 → 600 nm, speed −4-5 %",
            ["N", "stable speed (µm/s)", "critical size (nm)"],
            [speed, crit],
        ),
        (
            7,
            "T2 (D = 15/nm, φ = 1): dissipation grows with N, saturates past N ≈ 4 (+8.5 % at N = 8)",
            ["N", "dissipated (1e8 pN·nm)", "initiation toughness (1e8 pN·nm)"],
            [("energy_dissipated", 1e-8, 3), ("initiation_toughness", 1e-8, 3)],
        ),
        (
            8,
            "T3 (N = 8, φ = 1): peak f_avg linear in D; edge displacement at failure grows weakly",
            ["D (1/nm)", "peak f_avg (pN/nm)", "edge displacement at failure (nm)"],
            [("peak_f_avg", 1.0, 4), ("edge_displacement_at_failure", 1.0, 4)],
        ),
        (
            9,
            "T4 (N = 8, φ = 1): higher D delays initiation, larger critical size, crack 20-30 % slower per +5/nm",
            ["D (1/nm)", "initiation (s)", "stable speed (µm/s)", "critical size (nm)"],
            [("initiation_time", 1.0, 4), speed, crit],
        ),
        (
            10,
            "T5 (D = 10/nm, N = 8): speed rises with φ (+23 % from 0 to 1), critical size slightly smaller",
            ["φ", "stable speed (µm/s)", "critical size (nm)"],
            [speed, crit],
        ),
    ]
    for fig, title, header, keys in sections:
        m = load(args.results, fig)
        print(f"### Fig. {fig}: {title}\n")
        if m is None:
            print("(not run)\n")
            continue
        print(f"{m['seeds']} seeds, {m['n_blocks']} blocks\n")
        print(table(header, rows_for(m, keys)) + "\n")


if __name__ == "__main__":
    main()
