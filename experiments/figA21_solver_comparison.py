"""Fig. A2.1: the quasistatic and the dynamic (Newmark) solvers on one benchmark problem
(SPEC 10, T7): a 6-block mineralized chain, elastic throughout, pulled at 10⁵ nm/s to full
detachment.

    python experiments/figA21_solver_comparison.py [--out results/figA21]

(a) interface (polymer) force vs edge displacement, both solvers; (b) block
displacements vs time; (c) the dynamic run's blocks about the quasistatic ones
(the ringing that ruptures set off). Writes figA21.png, figA21_curves.csv and
figA21.json (event agreement: count, largest relative differences of event
times and extensions).
"""

import argparse
import csv
import json
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.study import plotting  # noqa: E402


def config(mode):
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=6, length=120.0, mineralization=1.0),
        population=sb.PopulationParams(density=1.5, n_bonds=2),
        loading=sb.LoadingParams(speed=1e5, duration=3e-3),
        solver=sb.SolverParams(dt_max=5e-4, output_interval=1e-5),
        dynamic=sb.DynamicParams(
            mode=mode, max_duration=3e-3, output_interval=1e-5, output_rows=400
        ),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="results/figA21")
    ap.add_argument("--seed", type=int, default=2)
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    key = jax.random.PRNGKey(args.seed)
    qs = sb.simulate(config("quasistatic"), key)
    dy = sb.simulate(config("dynamic"), key)

    runs = {}
    for name, r in (("quasistatic", qs), ("dynamic", dy)):
        k = int(r.n_outputs)
        runs[name] = {
            "t": np.asarray(r.time[:k]),
            "u0": np.asarray(r.edge_displacement[:k]),
            "f": np.asarray(r.interface_force[:k]),
            "u": np.asarray(r.block_displacement[:k]),
        }
    fig, (ax_a, ax_b, ax_c) = plotting.figure(1, 3, figsize=(14, 4))
    for name, style in (("quasistatic", "-"), ("dynamic", "--")):
        c = runs[name]
        ax_a.plot(c["u0"], c["f"] * 1e-3, style, lw=0.9, label=name)
        for i in (1, 3, 5):
            ax_b.plot(c["t"] * 1e3, c["u"][:, i], style, lw=0.9, label=f"{name}, block {i}")
    q, d = runs["quasistatic"], runs["dynamic"]
    for i in (1, 3, 5):
        ax_c.plot(
            d["t"] * 1e3,
            d["u"][:, i] - np.interp(d["t"], q["t"], q["u"][:, i]),
            lw=0.8,
            label=f"block {i}",
        )
    ax_a.set_xlabel("edge displacement (nm)")
    ax_a.set_ylabel("interface force (nN)")
    ax_b.set_xlabel("time (ms)")
    ax_b.set_ylabel("block displacement (nm)")
    ax_c.set_xlabel("time (ms)")
    ax_c.set_ylabel("dynamic - quasistatic (nm)")
    for ax in (ax_a, ax_b, ax_c):
        ax.legend(frameon=False, fontsize=6)
    plotting.save(fig, out / "figA21.png")

    et_q, et_d = np.asarray(qs.event_time), np.asarray(dy.event_time)
    ex_q, ex_d = np.asarray(qs.event_extension), np.asarray(dy.event_extension)
    hit = ~np.isnan(et_q)
    summary = {
        "events_quasistatic": int(hit.sum()),
        "events_dynamic": int((~np.isnan(et_d)).sum()),
        "same_events": bool(np.array_equal(np.isnan(et_q), np.isnan(et_d))),
        "max_rel_diff_event_time": float(np.max(np.abs(et_d[hit] - et_q[hit]) / et_q[hit])),
        "max_rel_diff_event_extension": float(
            np.max(np.abs(ex_d[hit] - ex_q[hit]) / np.abs(ex_q[hit]))
        ),
        "dynamic_trial_steps": int(dy.stats["dynamic_trial_steps"]),
        "quasistatic_trial_steps": int(qs.stats["trial_steps"]),
    }
    (out / "figA21.json").write_text(json.dumps(summary, indent=2))
    with (out / "figA21_curves.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["solver", "time_s", "edge_displacement_nm", "interface_force_pN"])
        for name, c in runs.items():
            for row in zip(c["t"], c["u0"], c["f"], strict=True):
                w.writerow([name, *row])
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
