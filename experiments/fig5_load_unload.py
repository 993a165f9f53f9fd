"""Paper Fig. 5: a bundle loaded, unloaded and reloaded. While unloading no bond
breaks and the force retraces Eq. (1) with the available lengths frozen at the
turning point. Writes fig5.png, fig5_curves.csv, fig5_events.csv.

    python experiments/fig5_load_unload.py [--out results/fig5] [--seed 0]
"""

import argparse
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.study import plotting  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="results/fig5", help="output folder (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-bundle", type=int, default=100)
    ap.add_argument("--n-bonds", type=int, default=4)
    ap.add_argument("--speed", type=float, default=1e3, help="nm/s")
    ap.add_argument(
        "--waypoints",
        type=float,
        nargs="+",
        default=[100.0, 40.0, 150.0, 70.0, 260.0],
        help="extensions visited in turn (nm)",
    )
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    params = sb.PolymerParams()
    bundle = sb.sample_population(jax.random.PRNGKey(args.seed), args.n_bundle, args.n_bonds)
    proto = sb.load_unload(args.speed, args.waypoints)
    res = sb.pull(bundle, params, protocol=proto, solver=sb.SolverParams(max_steps=60_000))

    t = np.asarray(res.time)
    x = np.asarray(res.extension)
    f = np.asarray(res.force) / 1e3
    unloading = np.zeros_like(t, dtype=bool)
    unloading[1:] = np.diff(x) < 0
    fig, ax = plotting.figure(figsize=(5.5, 3.8))
    ax.plot(
        np.where(~unloading, x, np.nan),
        np.where(~unloading, f, np.nan),
        color="tab:blue",
        lw=0.9,
        label="loading",
    )
    ax.plot(
        np.where(unloading, x, np.nan),
        np.where(unloading, f, np.nan),
        color="black",
        lw=1.2,
        label="unloading",
    )
    ax.set_xlabel("extension (nm)")
    ax.set_ylabel("force (nN)")
    ax.set_title(
        f"load-unload of {args.n_bundle} polymers, N = {args.n_bonds}, {args.speed:g} nm/s"
    )
    ax.legend(frameon=False, fontsize=8)
    png = plotting.save(fig, out / "fig5.png")
    plotting.write_curves_csv(out / "fig5_curves.csv", [res], ["load_unload"], label_name="run")
    plotting.write_events_csv(out / "fig5_events.csv", [res], ["load_unload"], label_name="run")

    ev = res.events.flat()
    times = np.asarray(proto.times)
    in_unload = np.zeros(ev["time"].shape, bool)
    for i in range(1, len(times) - 1):
        if args.waypoints[i] < args.waypoints[i - 1]:
            in_unload |= (ev["time"] > times[i]) & (ev["time"] <= times[i + 1])
    print(
        f"events: {len(ev['time'])}, during unloading: {int(in_unload.sum())}; peak {f.max():.2f} nN"
    )
    print(f"wrote {png} and CSVs in {out}")


if __name__ == "__main__":
    main()
