"""The paper's parametric studies, Figs. 6-10 (SPEC 10, trends T1-T5), over seeds.

    python experiments/parametric_study.py --fig 6 [--seeds 8] [--out results/fig6]
    python experiments/parametric_study.py --fig 6 --n-blocks 20 --seeds 2   # a quick, reduced look

Fig. 6: crack length vs time and stable speed vs N (D = 25/nm, φ = 1)       T1
Fig. 7: dissipated energy vs crack position, total vs N (D = 15/nm, φ = 1)  T2
Fig. 8: f_avg vs edge displacement and peak f_avg vs D (N = 8, φ = 1)       T3
Fig. 9: crack length vs time and crack speed vs D (N = 8, φ = 1)            T4
Fig. 10: crack length vs time and speed vs φ (D = 10/nm, N = 8)             T5

Writes figN.png, figN_runs.csv (one row per value and seed) and figN_metrics.json
(mean ± std over seeds). Paper scale (100 blocks, up to 50 000 polymers) takes
about a minute per run on 2 cores.
"""

import argparse
import csv
import hashlib
import json
import pathlib
import time
import types

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax import plotting  # noqa: E402

STUDIES = {
    6: dict(param="n_bonds", values=[0, 2, 4, 6, 8], density=25.0, mineralization=1.0),
    7: dict(param="n_bonds", values=[0, 2, 4, 6, 8], density=15.0, mineralization=1.0),
    8: dict(param="density", values=[5.0, 10.0, 15.0, 20.0, 25.0], n_bonds=8, mineralization=1.0),
    9: dict(param="density", values=[5.0, 10.0, 15.0, 20.0, 25.0], n_bonds=8, mineralization=1.0),
    10: dict(param="mineralization", values=[0.0, 0.25, 0.5, 0.75, 1.0], density=10.0, n_bonds=8),
}
# the scalars of crack_metrics, less the times a study does not tabulate
SCALARS = tuple(
    k for k in sb.metrics.SCALAR_METRICS if k not in ("critical_time", "instability_time")
)


CURVE_FIELDS = (  # [T] per output row, kept up to n_outputs
    "time",
    "edge_displacement",
    "crack_length",
    "interface_force",
    "f_avg",
    "n_attached",
)
RUN_FIELDS = CURVE_FIELDS + ("block_detach_time", "n_outputs", "result", "instability_time")


def _run_name(cfg, seed):
    """A cache file name that changes whenever a setting the run depends on does."""
    # what a quasistatic interface-failure run depends on (the dynamic solver's
    # settings enter only through its mode: these studies do not switch)
    key = (cfg.fibril, cfg.population, cfg.polymer, cfg.loading, cfg.solver, cfg.thresholds)
    digest = hashlib.sha256((repr(key) + cfg.dynamic.mode).encode()).hexdigest()[:16]
    return f"run_{digest}_seed{seed}.npz"


def cached_run(cache, cfg, seed):
    """Run (cfg, seed) or load it from `cache`; a cached run is a SimpleNamespace.

    What is kept is what `sb.crack_metrics` and the figures read, so metrics can
    be recomputed (new kappa or window) without re-running.
    """
    path = cache / _run_name(cfg, seed)
    if not path.exists():
        t0 = time.perf_counter()
        res = sb.simulate(cfg, jax.random.PRNGKey(seed))
        wall = time.perf_counter() - t0
        k = int(res.n_outputs)
        arrays = {f: np.asarray(getattr(res, f)) for f in RUN_FIELDS}
        for f in CURVE_FIELDS:
            arrays[f] = arrays[f][:k]
        arrays["dissipated"] = np.asarray(res.energy["dissipated"])[:k]
        arrays["block_length"] = np.asarray(res.block_length)
        arrays["wall_s"] = np.asarray(wall)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)  # a killed run leaves no half-written cache entry
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    res = types.SimpleNamespace(**{f: d[f] for f in RUN_FIELDS})
    res.energy = {"dissipated": d["dissipated"]}
    res.block_length = float(d["block_length"])
    return res, float(d["wall_s"])


def config_for(study, value, n_blocks):
    s = dict(study)
    s[s.pop("param")] = value
    s.pop("values")
    return sb.ChainConfig(
        fibril=sb.FibrilParams(
            n_blocks=n_blocks, length=20.0 * n_blocks, mineralization=float(s["mineralization"])
        ),
        population=sb.PopulationParams(density=float(s["density"]), n_bonds=int(s["n_bonds"])),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--fig", type=int, required=True, choices=sorted(STUDIES))
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument(
        "--n-blocks", type=int, default=100, help="reduce for a quick look (paper: 100)"
    )
    ap.add_argument("--out", default=None, help="output folder (default: results/figN)")
    ap.add_argument(
        "--values", type=float, nargs="+", default=None, help="override the study's values"
    )
    ap.add_argument(
        "--cache", default=None, help="folder of per-run results, reused (default: OUT/runs)"
    )
    ap.add_argument("--kappa", type=float, default=3.0, help="runaway factor (SPEC 8)")
    ap.add_argument(
        "--window", type=int, default=3, help="jumps in the running crack speed (SPEC 8)"
    )
    args = ap.parse_args(argv)
    study = dict(STUDIES[args.fig])
    if args.values is not None:
        cast = int if study["param"] == "n_bonds" else float
        study["values"] = [cast(v) for v in args.values]
    out = pathlib.Path(args.out or f"results/fig{args.fig}")
    out.mkdir(parents=True, exist_ok=True)

    runs, curves = [], {}
    cache = pathlib.Path(args.cache or out / "runs")
    cache.mkdir(parents=True, exist_ok=True)
    for value in study["values"]:
        cfg = config_for(study, value, args.n_blocks)
        for seed in range(args.seeds):
            res, wall = cached_run(cache, cfg, seed)
            m = sb.crack_metrics(res, kappa=args.kappa, window=args.window)
            k = int(res.n_outputs)
            runs.append(
                {
                    "value": value,
                    "seed": seed,
                    "wall_s": wall,
                    "result": int(res.result),
                    **{key: m[key] for key in SCALARS},
                }
            )
            if seed == 0:
                curves[value] = {
                    "time": np.asarray(res.time[:k]),
                    "crack": np.asarray(res.crack_length[:k]),
                    "u0": np.asarray(res.edge_displacement[:k]),
                    "f_avg": np.asarray(res.f_avg[:k]),
                    "dissipated": np.asarray(res.energy["dissipated"][:k]),
                    "jumps": sb.metrics.exact_crack_jumps(res.block_detach_time, res.block_length),
                }
            print(
                f"{study['param']} = {value}, seed {seed}: "
                + ", ".join(
                    f"{key} = {m[key]:.4g}"
                    for key in ("initiation_time", "stable_speed", "critical_length")
                )
                + f" ({wall:.1f} s)",
                flush=True,
            )

    with (out / f"fig{args.fig}_runs.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(runs[0]))
        w.writeheader()
        w.writerows(runs)
    summary = {}
    for value in study["values"]:
        rows = [r for r in runs if r["value"] == value]
        summary[str(value)] = {
            key: {
                "mean": float(np.nanmean([r[key] for r in rows])),
                "std": float(np.nanstd([r[key] for r in rows])),
            }
            for key in SCALARS
        }
    meta = {
        "figure": args.fig,
        "param": study["param"],
        "seeds": args.seeds,
        "n_blocks": args.n_blocks,
        "study": {k: v for k, v in study.items() if k != "values"},
        "metrics": summary,
    }
    (out / f"fig{args.fig}_metrics.json").write_text(json.dumps(meta, indent=2))

    fig, (ax_a, ax_b) = plotting.figure(1, 2, figsize=(10, 3.8))
    vals = study["values"]
    if args.fig in (8,):
        for v in vals:
            ax_a.plot(curves[v]["u0"], curves[v]["f_avg"], lw=0.9, label=f"D = {v:g}/nm")
        ax_a.set_xlabel("edge displacement (nm)")
        ax_a.set_ylabel("f_avg (pN/nm)")
        key, label = "peak_f_avg", "peak f_avg (pN/nm)"
    elif args.fig == 7:
        for v in vals:
            t_j, c_j = curves[v]["jumps"]
            diss = np.interp(t_j, curves[v]["time"], curves[v]["dissipated"])
            ax_a.plot(c_j, diss * 1e-21, ".-", lw=0.9, label=f"N = {v}")
        ax_a.set_xlabel("crack position (nm)")
        ax_a.set_ylabel("dissipated energy (J)")
        key, label = "energy_dissipated", "total dissipated (pN nm)"
    else:
        for v in vals:
            t_j, c_j = curves[v]["jumps"]
            ax_a.step(t_j, c_j, where="post", lw=0.9, label=f"{study['param']} = {v:g}")
        ax_a.set_xlabel("time (s)")
        ax_a.set_ylabel("crack length (nm)")
        key, label = "stable_speed", "stable crack speed (nm/s)"
    ax_a.legend(frameon=False, fontsize=7)
    ax_a.tick_params(axis="x", labelrotation=30)
    means = [summary[str(v)][key]["mean"] for v in vals]
    stds = [summary[str(v)][key]["std"] for v in vals]
    ax_b.errorbar(vals, means, yerr=stds, color="tab:red", marker="o", capsize=3)
    ax_b.set_xlabel(study["param"])
    ax_b.set_ylabel(label)
    ax_b.set_title(f"{args.seeds} seeds, mean ± std")
    png = plotting.save(fig, out / f"fig{args.fig}.png")
    print(f"wrote {png}, {out / f'fig{args.fig}_runs.csv'}, {out / f'fig{args.fig}_metrics.json'}")


if __name__ == "__main__":
    main()
