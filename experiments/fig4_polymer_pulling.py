"""Paper Fig. 4: force-extension of one polymer (N = 4) and of a bundle of 100
polymers (N = 4), pulled at 10^2, 10^3 and 10^4 nm/s (SPEC 9: the paper's axis
says m/s; read nm/s). Writes fig4.png, fig4_curves.csv, fig4_events.csv and
prints the rupture-force ranges to compare with SPEC 9.

    python experiments/fig4_polymer_pulling.py [--out results/fig4] [--seed 0]
"""

import argparse
import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.study import plotting  # noqa: E402

SPEEDS = (1e2, 1e3, 1e4)


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", default="results/fig4", help="output folder (default: %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-bundle", type=int, default=100, help="polymers in the bundle")
    ap.add_argument("--n-bonds", type=int, default=4)
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    params = sb.PolymerParams()
    key_single, key_bundle = jax.random.split(jax.random.PRNGKey(args.seed))
    single = sb.sample_population(key_single, 1, args.n_bonds)
    bundle = sb.sample_population(key_bundle, args.n_bundle, args.n_bonds)
    x_max = 1.05 * float(np.max(bundle.contour_length))
    solver = sb.SolverParams(max_steps=60_000)

    res_single = [sb.pull(single, params, v, x_max, solver=solver) for v in SPEEDS]
    res_bundle = [sb.pull(bundle, params, v, x_max, solver=solver) for v in SPEEDS]

    fig, (ax_a, ax_b) = plotting.figure(1, 2, figsize=(10, 3.8))
    labels = [f"v = 1e{int(np.log10(v))} nm/s" for v in SPEEDS]
    colours = [plotting.SPEED_COLOURS[v] for v in SPEEDS]
    plotting.plot_force_extension(ax_a, res_single, labels, colours)
    ax_a.set_title(f"(a) one polymer, N = {args.n_bonds}")
    plotting.plot_force_extension(ax_b, res_bundle, labels, colours, unit="nN")
    ax_b.set_title(f"(b) bundle of {args.n_bundle} polymers, N = {args.n_bonds}")
    png = plotting.save(fig, out / "fig4.png")
    plotting.write_curves_csv(
        out / "fig4_curves.csv",
        res_single + res_bundle,
        [f"single:{v:g}" for v in SPEEDS] + [f"bundle:{v:g}" for v in SPEEDS],
    )
    plotting.write_events_csv(
        out / "fig4_events.csv",
        res_single + res_bundle,
        [f"single:{v:g}" for v in SPEEDS] + [f"bundle:{v:g}" for v in SPEEDS],
    )

    print(
        f"one polymer: Lc = {float(single.contour_length[0]):.1f} nm, L0 = {float(single.initial_length[0]):.1f} nm"
    )
    print(
        f"{'speed (nm/s)':>12} | {'loop ruptures (pN)':>20} | {'end bond (pN)':>13} | {'bundle peak (nN)':>16}"
    )
    for v, rs, rb in zip(SPEEDS, res_single, res_bundle, strict=False):
        ev = rs.events.flat()
        loops = ev["force"][ev["kind"] == "sacrificial"]
        end = ev["force"][ev["kind"] == "end"]
        rng = f"{loops.min():.0f}-{loops.max():.0f}" if loops.size else "-"
        print(
            f"{v:>12.0e} | {rng:>20} | {end.max():>13.0f} | {float(np.max(rb.force)) / 1e3:>16.2f}"
        )
    print(f"wrote {png} and CSVs in {out}")


if __name__ == "__main__":
    main()
