"""The T1-T7 table (SPEC 10) from the studies' stored metrics, with 95 % intervals and verdicts.

    python experiments/trend_table.py [--results results]

Reads results/fig{6,7,8,9,10,L}/figN_metrics.json (parametric_study.py), and
results/fig11_12/fig11_12.json and results/figA21/figA21.json where present. Each
trend's effect is a difference between two values of the study's parameter, as a
mean over seeds with a 95 % Welch interval. Verdicts: "reproduced" (the interval
excludes zero on the paper's side; where the paper gives a size the interval
holding it or not is said), "not reproduced" (it excludes zero on the other
side), "not resolved" (it holds zero); then the seeds per value that would
resolve an effect of the paper's size (80 % power, 5 % two-sided) are given.
"""

import argparse
import json
import math
import pathlib

import numpy as np

from sbhl_jax.study.metrics import mean_interval, t_quantile_975

Z = 1.96 + 0.84  # two-sided 5 %, power 80 %


def load(root, name):
    path = pathlib.Path(root) / name
    return json.loads(path.read_text()) if path.exists() else None


def values_of(m, value, key):
    v = np.array([r[key] for r in m["per_seed"] if float(r["value"]) == float(value)], float)
    return v[np.isfinite(v)]


def effect(m, a, b, key, relative=True):
    """(mean of b - a, half-width of its 95 % Welch interval, pooled std, mean of a), relative
    to the mean at a when `relative`."""
    xa, xb = values_of(m, a, key), values_of(m, b, key)
    va, vb = xa.var(ddof=1) / len(xa), xb.var(ddof=1) / len(xb)
    se = math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va**2 / (len(xa) - 1) + vb**2 / (len(xb) - 1)) if se > 0 else 1e9
    d, hw = xb.mean() - xa.mean(), t_quantile_975(df) * se
    sd = math.sqrt(0.5 * (xa.var(ddof=1) + xb.var(ddof=1)))
    scale = abs(xa.mean()) if relative else 1.0
    return d / scale, hw / scale, sd / scale, xa.mean()


def verdict(d, hw, sign, size, sd):
    """The verdict on an effect d ± hw against the paper's sign (+1/-1) and size (None: the
    paper gives none), and the seeds per value that would resolve an effect of that size."""
    lo, hi = d - hw, d + hw
    if lo > 0 or hi < 0:
        if (lo > 0) != (sign > 0):
            return "not reproduced (opposite sign)", None
        if size is not None and not lo <= size <= hi:
            return f"reproduced in sign; the size differs (paper {pct(size)})", None
        return "reproduced", None
    if size is None:
        return "not resolved", None
    return "not resolved", math.ceil(2 * (Z * sd / abs(size)) ** 2)


def pct(x):
    return f"{100 * x:+.1f} %"


def mean_ci(m, value, key, scale=1.0, digits=3):
    v = values_of(m, value, key) * scale
    if len(v) == 0:
        return "n/a"
    _, hw, _ = mean_interval(v)
    return f"{v.mean():.{digits}g} ± {hw:.2g}"


#: (trend, effect, the paper's words, study, from, to, metric, paper's sign, paper's relative
#: size or None, display scale, unit); study "6x"/"9x": the reruns with more seeds
TRENDS = (
    ("T1", "critical size, N 0 → 8 (D = 25)", "510 → 600 nm (+18 %)", 6, 0, 8, "critical_length", +1, 0.18, 1.0, "nm"),
    ("T1", "stable speed, N 0 → 8", "−4-5 %", 6, 0, 8, "stable_speed", -1, -0.045, 1e-3, "µm/s"),
    ("T1", "stable speed saturates for N ≥ 4", "yes", 6, None, None, "stable_speed", 0, None, 1e-3, "µm/s"),
    ("T2", "dissipated energy, N 0 → 8 (D = 15)", "+8.5 %", 7, 0, 8, "energy_dissipated", +1, 0.085, 1e-8, "1e8 pN·nm"),
    ("T2", "dissipation saturates past N ≈ 4", "yes", 7, None, None, "energy_dissipated", 0, None, 1e-8, "1e8 pN·nm"),
    ("T2", "initiation toughness, N 0 → 8", "grows", 7, 0, 8, "initiation_toughness", +1, None, 1e-8, "1e8 pN·nm"),
    ("T3", "peak f_avg, D 5 → 25", "linear in D (+400 %)", 8, 5.0, 25.0, "peak_f_avg", +1, 4.0, 1.0, "pN/nm"),
    ("T3", "edge displacement at failure, D 5 → 25", "grows weakly", 8, 5.0, 25.0, "edge_displacement_at_failure", +1, None, 1.0, "nm"),
    ("T4", "initiation time, D 5 → 25", "delayed", 9, 5.0, 25.0, "initiation_time", +1, None, 1.0, "s"),
    ("T4", "critical size, D 10 → 25", "larger", 9, 10.0, 25.0, "critical_length", +1, None, 1.0, "nm"),
    ("T4", "stable speed, D 10 → 15", "−20-30 % per +5/nm", 9, 10.0, 15.0, "stable_speed", -1, -0.25, 1e-3, "µm/s"),
    ("T4", "stable speed, D 20 → 25", "−20-30 % per +5/nm", 9, 20.0, 25.0, "stable_speed", -1, -0.25, 1e-3, "µm/s"),
    ("T5", "stable speed, φ 0 → 1 (D = 10)", "+23 %", 10, 0.0, 1.0, "stable_speed", +1, 0.23, 1e-3, "µm/s"),
    ("T5", "critical size, φ 0 → 1", "slightly smaller", 10, 0.0, 1.0, "critical_length", -1, None, 1.0, "nm"),
    # the same effects in the crack-growth metrics (docs/model/crack_growth.md): the speed
    # over 20-200 nm of crack and the crack length where the wake stretch peaks
    ("T1", "window speed, N 0 → 8", "−4-5 %", 6, 0, 8, "window_speed", -1, -0.045, 1e-3, "µm/s"),
    ("T1", "window speed saturates for N ≥ 4", "yes", 6, None, None, "window_speed", 0, None, 1e-3, "µm/s"),
    ("T1", "wake critical size, N 0 → 8", "510 → 600 nm (+18 %)", 6, 0, 8, "critical_length_wake", +1, 0.18, 1.0, "nm"),
    ("T4", "wake critical size, D 10 → 25", "larger", 9, 10.0, 25.0, "critical_length_wake", +1, None, 1.0, "nm"),
    ("T4", "window speed, D 10 → 15", "−20-30 % per +5/nm", 9, 10.0, 15.0, "window_speed", -1, -0.25, 1e-3, "µm/s"),
    ("T4", "window speed, D 20 → 25", "−20-30 % per +5/nm", 9, 20.0, 25.0, "window_speed", -1, -0.25, 1e-3, "µm/s"),
    ("T5", "window speed, φ 0 → 1 (D = 10)", "+23 %", 10, 0.0, 1.0, "window_speed", +1, 0.23, 1e-3, "µm/s"),
    ("T5", "wake critical size, φ 0 → 1", "slightly smaller", 10, 0.0, 1.0, "critical_length_wake", -1, None, 1.0, "nm"),
    # the effects 8 seeds did not resolve, rerun with as many seeds as resolve them
    # (parametric_study.py --fig 6 --values 0 4 8 --seeds 24 --out results/fig6_24seeds, and
    # --fig 9 --values 5 25 --seeds 36 --out results/fig9_36seeds)
    ("T1", "stable speed, N 0 → 8", "−4-5 %", "6x", 0, 8, "stable_speed", -1, -0.045, 1e-3, "µm/s"),
    ("T1", "stable speed saturates for N ≥ 4", "yes", "6x", None, None, "stable_speed", 0, None, 1e-3, "µm/s"),
    ("T1", "critical size, N 0 → 8", "510 → 600 nm (+18 %)", "6x", 0, 8, "critical_length", +1, 0.18, 1.0, "nm"),
    ("T4", "initiation time, D 5 → 25", "delayed", "9x", 5.0, 25.0, "initiation_time", +1, None, 1.0, "s"),
)  # fmt: skip


def _saturation(m, key):
    """(verdict, N 4 → 8 change, its half-width): saturated when N 4 → 8 holds under a
    quarter of the N 0 → 8 change."""
    late, hw, _, _ = effect(m, 4, 8, key)
    total, _, _, _ = effect(m, 0, 8, key)
    frac = late / total if total else float("nan")
    if abs(late) <= hw:
        return "not resolved (the N 4 → 8 change holds zero)", late, hw
    word = "reproduced" if frac < 0.25 else "not reproduced"
    return f"{word}: N 4 → 8 is {100 * frac:.0f} % of the N 0 → 8 change", late, hw


def rows(res):
    out = []
    for trend, what, paper_text, study, a, b, key, sign, size, scale, unit in TRENDS:
        m = res.get(study)
        if m is None:
            if study in (6, 7, 8, 9, 10):  # the reruns are optional rows
                out.append([trend, what, paper_text, "(not run)", "", "not run"])
            continue
        if sign == 0:
            a, b = 4, 8
            v, d, hw = _saturation(m, key)
        else:
            d, hw, sd, _ = effect(m, a, b, key)
            v, need = verdict(d, hw, sign, size, sd)
            if need is not None:
                v += f": {need} seeds per value would resolve the paper's size"
        ends = f"{mean_ci(m, a, key, scale)} → {mean_ci(m, b, key, scale)} {unit}".strip()
        shown = f"{ends}; {pct(d)} ± {100 * hw:.1f} %"
        out.append([trend, what, paper_text, shown, f"{m['seeds']}", v])
    return out


def linearity(m):
    """Peak f_avg per unit D at each D, and the largest departure from their mean."""
    ds = sorted({float(r["value"]) for r in m["per_seed"]})
    per = [values_of(m, d, "peak_f_avg").mean() / d for d in ds]
    return ds, per, max(abs(p / np.mean(per) - 1) for p in per)


SPEED = ("stable_speed", "stable speed (µm/s)", 1e-3)
CRIT = ("critical_length", "critical size (nm)", 1.0)
INIT = ("initiation_time", "initiation (s)", 1.0)
WINDOW = ("window_speed", "window speed 20-200 nm (µm/s)", 1e-3)
WAKE = ("wake_ratio", "wake ratio", 1.0)
CRIT_WAKE = ("critical_length_wake", "wake critical size (nm)", 1.0)
ACCEL = ("stable_acceleration", "first segment's speed-up", 1.0)
FIGURE_TABLES = (
    (6, "N at D = 25/nm, φ = 1", [SPEED, CRIT, INIT, WINDOW, WAKE, CRIT_WAKE, ACCEL]),
    (
        7,
        "N at D = 15/nm, φ = 1",
        [
            ("energy_dissipated", "dissipated (1e8 pN·nm)", 1e-8),
            ("initiation_toughness", "initiation toughness (1e8 pN·nm)", 1e-8),
        ],
    ),
    (
        8,
        "D at N = 8, φ = 1",
        [
            ("peak_f_avg", "peak f_avg (pN/nm)", 1.0),
            ("edge_displacement_at_peak", "u0 at peak (nm)", 1.0),
            ("edge_displacement_at_failure", "u0 at failure (nm)", 1.0),
        ],
    ),
    (9, "D at N = 8, φ = 1", [INIT, SPEED, CRIT, WINDOW, WAKE, CRIT_WAKE, ACCEL]),
    (10, "φ at D = 10/nm, N = 8", [SPEED, CRIT, WINDOW, WAKE, CRIT_WAKE, ACCEL]),
    (
        "L",
        "chain length (blocks of 20 nm) at D = 25/nm, N = 8, φ = 1",
        [
            SPEED,
            CRIT,
            INIT,
            WINDOW,
            WAKE,
            CRIT_WAKE,
            ACCEL,
            ("dissipated_per_length", "dissipated per length (1e5 pN·nm/nm)", 1e-5),
            ("peak_f_avg", "peak f_avg (pN/nm)", 1.0),
        ],
    ),
)


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--results", default="results")
    args = ap.parse_args(argv)
    res = {k: load(args.results, f"fig{k}/fig{k}_metrics.json") for k in (6, 7, 8, 9, 10, "L")}
    res["6x"] = load(args.results, "fig6_24seeds/fig6_metrics.json")
    res["9x"] = load(args.results, "fig9_36seeds/fig9_metrics.json")
    for key, title, cols in FIGURE_TABLES:
        m = res.get(key)
        if m is None:
            continue
        print(f"### Fig. {key}: {title} ({m['seeds']} seeds, mean ± 95 % interval)\n")
        print("| " + " | ".join([m["param"]] + [c[1] for c in cols]) + " |")
        print("|" + "---|" * (len(cols) + 1))
        for value in m["metrics"]:
            cells = [mean_ci(m, value, c[0], c[2], 3) for c in cols]
            print("| " + " | ".join([f"{float(value):g}"] + cells) + " |")
        print()
    print(
        "| trend | effect | paper | here: mean ± 95 % interval; effect ± 95 % | seeds | verdict |"
    )
    print("|---|---|---|---|---|---|")
    for r in rows(res):
        print("| " + " | ".join(r) + " |")
    if res[8] is not None:
        ds, per, dev = linearity(res[8])
        print(
            "\nT3 linearity: peak f_avg / D = "
            + ", ".join(f"{p:.1f}" for p in per)
            + f" pN/nm per 1/nm at D = {', '.join(f'{d:g}' for d in ds)}: within {100 * dev:.1f} % of their mean"
        )
    if res[9] is not None:
        onset = [r["dynamic_onset"] for r in res[9]["per_seed"] if float(r["value"]) == 5.0]
        spread = values_of(res[9], 5.0, "critical_length")
        print(
            f"T4 at D = 5: onsets {sorted(set(onset))}; critical sizes {', '.join(f'{c:.0f}' for c in spread)} nm "
            "(a stable phase, if any, is not reproducible from seed to seed)"
        )
    t6 = load(args.results, "fig11_12/fig11_12.json")
    if t6 is None:
        print(
            "\nT6 (φ = 0, D = 25, Figs. 11-12): not run (experiments/fig11_12_fibril_breakage.py)"
        )
    else:
        only_first = t6["springs_past_yield"] == [0]
        print(
            f"\nT6 (φ = 0, D = 25, paper scale, default dynamic settings): ended "
            f"{t6.get('ending')}; switch {t6['switch_time_s']:.5f} s, spring 0 broke "
            f"{(t6['break_time_s'] - t6['switch_time_s']) * 1e3:.3f} ms later; springs past yield "
            f"{t6['springs_past_yield']}; detached blocks {t6['detached_blocks']}: "
            + ("reproduced" if only_first and t6["detached_blocks"] == 0 else "not reproduced")
        )
    t7 = load(args.results, "figA21/figA21.json")
    if t7 is None:
        print("T7 (Fig. A2.1): not run (experiments/figA21_solver_comparison.py)")
    else:
        print("T7 (Fig. A2.1):", json.dumps(t7))


if __name__ == "__main__":
    main()
