"""The paper's parametric studies, Figs. 6-10 (SPEC 10, trends T1-T5), and the
chain-length study, over seeds, at paper scale.

    python experiments/parametric_study.py --all                 # every study, figure and table
    python experiments/parametric_study.py --fig 6 [--seeds 8]   # one figure (runs what is missing)
    python experiments/parametric_study.py --fig L               # the chain-length study
    python experiments/parametric_study.py --fig 6 --n-blocks 20 --seeds 2   # a quick, reduced look

Fig. 6: crack length vs time and stable speed vs N (D = 25/nm, φ = 1)       T1
Fig. 7: dissipated energy vs crack position, total vs N (D = 15/nm, φ = 1)  T2
Fig. 8: f_avg vs edge displacement and peak f_avg vs D (N = 8, φ = 1)       T3
Fig. 9: crack length vs time and crack speed vs D (N = 8, φ = 1)            T4
Fig. 10: crack length vs time and speed vs φ (D = 10/nm, N = 8)             T5

Fig. L: crack length vs time and the crack metrics vs chain length (25-200 blocks of 20 nm)

Every run is stored in a shared cache folder (`--cache`, default results/cache; one
.npz per config and seed, `sbhl_jax.runcache`) the moment it finishes, by one
single-threaded worker process per core: a figure is redrawn from the cache
without re-running, and an interrupted study loses no finished run. Writes
figN.png, figN_runs.csv (one row per value and seed) and figN_metrics.json (per
seed, and mean, std and 95 % interval over seeds). A paper-scale run takes about
10 s alone; the whole set (--all, 168 runs) 853 s on 2 cores from an empty cache.
"""

import argparse
import csv
import json
import pathlib
import time
import types

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.runs import runcache  # noqa: E402
from sbhl_jax.study import metrics, plotting  # noqa: E402

STUDIES = {
    6: dict(param="n_bonds", values=[0, 2, 4, 6, 8], density=25.0, mineralization=1.0),
    7: dict(param="n_bonds", values=[0, 2, 4, 6, 8], density=15.0, mineralization=1.0),
    8: dict(param="density", values=[5.0, 10.0, 15.0, 20.0, 25.0], n_bonds=8, mineralization=1.0),
    9: dict(param="density", values=[5.0, 10.0, 15.0, 20.0, 25.0], n_bonds=8, mineralization=1.0),
    10: dict(param="mineralization", values=[0.0, 0.25, 0.5, 0.75, 1.0], density=10.0, n_bonds=8),
    # the chain-length study: block length fixed at 20 nm, the Fig. 6 case otherwise; at
    # 200 blocks F_int reaches the fibril's yield force (0.107 s) before the crack starts,
    # and the run goes on dynamically, its yielded springs' slips followed by Newmark steps
    # and the chain between them by equilibrium steps (docs/model/dynamic.md)
    "L": dict(
        param="n_blocks",
        values=[25, 50, 100, 200],
        density=25.0,
        n_bonds=8,
        mineralization=1.0,
    ),
}
# the scalars of crack_metrics, less the times a study does not tabulate
SCALARS = tuple(k for k in metrics.SCALAR_METRICS if k not in ("critical_time", "instability_time"))


def config_for(study, value, n_blocks):
    s = dict(study)
    s[s.pop("param")] = value
    s.pop("values")
    n_blocks = int(s.get("n_blocks", n_blocks))
    return sb.ChainConfig(
        fibril=sb.FibrilParams(
            n_blocks=n_blocks, length=20.0 * n_blocks, mineralization=float(s["mineralization"])
        ),
        population=sb.PopulationParams(density=float(s["density"]), n_bonds=int(s["n_bonds"])),
        **({"dynamic": sb.DynamicParams(mode=s["mode"])} if "mode" in s else {}),
    )


def study_runs(study, seeds, n_blocks, first_seed=0):
    """(config, seed) of every run of a study."""
    return [
        (config_for(study, v, n_blocks), seed)
        for v in study["values"]
        for seed in range(first_seed, first_seed + seeds)
    ]


def summary_of(values) -> dict:
    """Mean, std, n and the half-width of a 95 % t-interval of the mean (NaN runs left out)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    mean, ci95, n = metrics.mean_interval(v)
    std = float(np.std(v, ddof=1)) if n > 1 else float("nan")
    return {"mean": mean, "std": std, "n": n, "ci95": ci95}


def study_metrics(
    cache, study, seeds, n_blocks, method="breakpoint", min_points=3, kappa=3.0, window=3
):
    """Per-run metric rows and seed-0 curves of a study, from the cache."""
    rows, curves = [], {}
    for value in study["values"]:
        cfg = config_for(study, value, n_blocks)
        for seed in range(seeds):
            res = runcache.load_run(cache, cfg, seed)
            m = sb.crack_metrics(
                res, kappa=kappa, min_points=min_points, window=window, method=method, config=cfg
            )
            length = float(res.fibril_length)
            rows.append(
                {
                    "value": value,
                    "seed": seed,
                    "wall_s": res.wall_s,
                    "result": int(res.result),
                    **{key: m[key] for key in SCALARS},
                    "dissipated_per_length": m["energy_dissipated"] / length,
                    "dynamic_onset": m["dynamic_onset"],
                    "stable_linear": m["stable_linear"],
                }
            )
            if seed == 0:
                curves[value] = types.SimpleNamespace(
                    time=res.time,
                    u0=res.edge_displacement,
                    f_avg=res.f_avg,
                    dissipated=res.energy["dissipated"],
                    jumps=metrics.exact_crack_jumps(res.block_detach_time, res.block_length),
                )
    return rows, curves


NUMERIC = SCALARS + ("dissipated_per_length",)


def draw(fig_id, study, rows, curves, seeds, out):
    summary = {
        str(v): {k: summary_of([r[k] for r in rows if r["value"] == v]) for k in NUMERIC}
        for v in study["values"]
    }
    vals = study["values"]
    fig, axes = plotting.figure(
        1, 2 if fig_id != "L" else 4, figsize=(10, 3.8) if fig_id != "L" else (20, 4.2)
    )
    ax_a = axes[0]
    if fig_id == 8:
        for v in vals:
            ax_a.plot(curves[v].u0, curves[v].f_avg, lw=0.9, label=f"D = {v:g}/nm")
        ax_a.set_xlabel("edge displacement (nm)")
        ax_a.set_ylabel("f_avg (pN/nm)")
        keys = [("peak_f_avg", "peak f_avg (pN/nm)")]
    elif fig_id == 7:
        for v in vals:
            t_j, c_j = curves[v].jumps
            diss = np.interp(t_j, curves[v].time, curves[v].dissipated)
            ax_a.plot(c_j, diss * 1e-21, ".-", lw=0.9, label=f"N = {v}")
        ax_a.set_xlabel("crack position (nm)")
        ax_a.set_ylabel("dissipated energy (J)")
        keys = [("energy_dissipated", "total dissipated (pN nm)")]
    else:
        for v in vals:
            t_j, c_j = curves[v].jumps
            ax_a.step(t_j, c_j, where="post", lw=0.9, label=f"{study['param']} = {v:g}")
        ax_a.set_xlabel("time (s)")
        ax_a.set_ylabel("crack length (nm)")
        keys = [("stable_speed", "stable crack speed (nm/s)")]
        if fig_id == "L":
            keys += [
                ("critical_length", "critical crack size (nm)"),
                ("dissipated_per_length", "dissipated per length (pN nm / nm)"),
            ]
    ax_a.legend(frameon=False, fontsize=7)
    ax_a.tick_params(axis="x", labelrotation=30)
    for ax, (key, label) in zip(axes[1:], keys, strict=True):
        means = [summary[str(v)][key]["mean"] for v in vals]
        ci = [summary[str(v)][key]["ci95"] for v in vals]
        ax.errorbar(vals, means, yerr=ci, color="tab:red", marker="o", capsize=3, label=key)
        also = {"stable_speed": "window_speed", "critical_length": "critical_length_wake"}
        if key in also:  # the crack-growth metric beside the breakpoint fit's
            means = [summary[str(v)][also[key]]["mean"] for v in vals]
            ci = [summary[str(v)][also[key]]["ci95"] for v in vals]
            ax.errorbar(
                vals, means, yerr=ci, color="tab:blue", marker="s", capsize=3, label=also[key]
            )
            ax.legend(frameon=False, fontsize=7)
        ax.set_xlabel(study["param"])
        ax.set_ylabel(label)
        ax.set_title(f"{seeds} seeds, mean ± 95 % interval", fontsize=8)
        if fig_id == "L":
            ax.set_xscale("log")
            ax.set_xticks(vals, [str(v) for v in vals])
            ax.minorticks_off()
            if key == "stable_speed":
                ax.set_yscale("log")
    fig.tight_layout()
    return summary, plotting.save(fig, out / f"fig{fig_id}.png")


def figure(fig_id, args, cache):
    study = dict(STUDIES[fig_id])
    if args.values is not None:
        cast = int if study["param"] in ("n_bonds", "n_blocks") else float
        study["values"] = [cast(v) for v in args.values]
    out = pathlib.Path(args.out or f"results/fig{fig_id}")
    out.mkdir(parents=True, exist_ok=True)
    wall = runcache.ensure_runs(
        cache, study_runs(study, args.seeds, args.n_blocks), workers=args.workers
    )
    rows, curves = study_metrics(
        cache,
        study,
        args.seeds,
        args.n_blocks,
        args.method,
        args.min_points,
        args.kappa,
        args.window,
    )
    for r in rows:
        print(
            f"{study['param']} = {r['value']}, seed {r['seed']}: "
            + ", ".join(
                f"{k} = {r[k]:.4g}" for k in ("initiation_time", "stable_speed", "critical_length")
            )
            + f" ({r['wall_s']:.1f} s)"
        )
    with (out / f"fig{fig_id}_runs.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    summary, png = draw(fig_id, study, rows, curves, args.seeds, out)
    meta = {
        "figure": fig_id,
        "param": study["param"],
        "seeds": args.seeds,
        "n_blocks": args.n_blocks,
        "metric": {
            "method": args.method,
            "min_points": args.min_points,
            "kappa": args.kappa,
            "window": args.window,
        },
        "study": {k: v for k, v in study.items() if k != "values"},
        "metrics": summary,
        "per_seed": rows,
        "compute_wall_s": wall,
    }
    (out / f"fig{fig_id}_metrics.json").write_text(json.dumps(meta, indent=2))
    print(f"wrote {png}, {out / f'fig{fig_id}_runs.csv'}, {out / f'fig{fig_id}_metrics.json'}")


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    which = ap.add_mutually_exclusive_group(required=True)
    which.add_argument("--fig", choices=[str(k) for k in STUDIES], help="one study")
    which.add_argument("--all", action="store_true", help="every study, figure and the trend table")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument(
        "--n-blocks", type=int, default=100, help="reduce for a quick look (paper: 100)"
    )
    ap.add_argument(
        "--out", default=None, help="output folder (default: results/figN; --all: results)"
    )
    ap.add_argument(
        "--values", type=float, nargs="+", default=None, help="override the study's values"
    )
    ap.add_argument(
        "--cache", default=None, help="folder of stored runs (default: results/cache, beside --out)"
    )
    ap.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: one per core)"
    )
    ap.add_argument(
        "--method",
        choices=metrics.METHODS,
        default="breakpoint",
        help="crack-metric rule (SPEC 8)",
    )
    ap.add_argument("--min-points", type=int, default=3, help="fewest blocks per fitted segment")
    ap.add_argument("--kappa", type=float, default=3.0, help="runaway factor (SPEC 8)")
    ap.add_argument(
        "--window", type=int, default=3, help="jumps in the running speed (--method runaway)"
    )
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    if args.all:
        root = pathlib.Path(args.out or "results")
        cache = pathlib.Path(args.cache or root / "cache")
        everything = [
            r
            for k, st in STUDIES.items()
            if k != 9
            for r in study_runs(st, args.seeds, args.n_blocks)
        ]
        wall = runcache.ensure_runs(cache, everything, workers=args.workers)
        print(f"runs: {wall:.0f} s of compute for those not stored")
        for k in STUDIES:
            figure(k, argparse.Namespace(**{**vars(args), "out": str(root / f"fig{k}")}), cache)
        import trend_table

        trend_table.main(["--results", str(root)])
    else:
        fig_id = args.fig if args.fig == "L" else int(args.fig)
        out = pathlib.Path(args.out or f"results/fig{fig_id}")
        cache = pathlib.Path(args.cache or out.parent / "cache")
        figure(fig_id, args, cache)
    print(f"wall time: {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
