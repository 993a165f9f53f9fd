"""Beyond the paper: a failure-mode map over polymer density D × mineralization φ.

Every (D, φ) pair is one run of a reduced chain under the default solver settings, and
the whole grid is one vmapped batch (`sb.simulate_batch`: populations padded to the
widest block, SPEC 2). Each run is quasistatic until a spring nears yield, then dynamic
(SPEC 7), and runs to its ending: every polymer detached (the crack ran along the
interface), a spring failed (fibril rupture, followed `settle_time` beyond), or the end
of loading. A yielded spring's slips are followed dynamically and the chain between
them by equilibrium steps (`DynamicParams.relax_transits`), so a fibril that yields
and flows plastically while the interface holds is followed to whichever comes.

    python experiments/failure_map.py                    # 5 × 5, reduced chain
    python experiments/failure_map.py --densities 6,12,18 --mineralizations 0,1

The chain: 10 blocks of 20 nm (L_f = 200 nm), side 20 nm (yield force 0.12 µN at φ = 0,
0.16 µN at φ = 1), N = 2 bonds per polymer, 1000 nm/s. The thin fibril keeps the
crossover at D ≈ 10-13/nm, where a run has 2000-4000 polymers; at the paper's
geometry (side ≈ 100 nm, 2 µm) the same crossover sits at D ≈ 21-29/nm (SPEC 9: peak
interface force 3.5 µN at D = 25 against yield forces of 3.0 and 4.0 µN).
Modes: fibril rupture (a spring failed), interface sliding (every polymer let go and
the fibril did no plastic work), yielding then sliding (the same after plastic work),
and neither by the end of loading. Writes failure_map.png, failure_map.csv and
failure_map.json to --out, and prints the wall time.
"""

import argparse
import csv
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.study import plotting  # noqa: E402

MODES = (
    "interface sliding",
    "fibril rupture",
    "fibril yielding, then interface sliding",
    "neither by the end of loading",
)


def config(density, mineralization):
    """The reduced chain at (D, φ), default solver settings; dynamic outputs every 10 µs."""
    return sb.ChainConfig(
        fibril=sb.FibrilParams(
            n_blocks=10, length=200.0, side=20.0, mineralization=float(mineralization)
        ),
        population=sb.PopulationParams(density=float(density), n_bonds=2),
        dynamic=sb.DynamicParams(output_interval=1e-5, output_rows=4000),
    )


def classify(res, i):
    """Failure mode of run i of a batched result, and the numbers behind it: fibril
    rupture when a spring failed, interface sliding when every polymer let go first
    (after plastic work of the fibril: yielding, then sliding)."""
    k = int(res.n_outputs[i])
    ending = int(res.ending[i])
    plastic = float(res.energy["dissipated_fibril"][i, k - 1]) > 0.0
    if ending == sb.ENDINGS.fibril_failed:
        mode = MODES[1]
    elif ending == sb.ENDINGS.detached:
        mode = MODES[2] if plastic else MODES[0]
    else:
        mode = MODES[3]
    return mode, {
        "ending": sb.ENDINGS(ending).name,
        "dissipated_pNnm": float(res.energy["dissipated"][i, k - 1]),
        "dissipated_fibril_pNnm": float(res.energy["dissipated_fibril"][i, k - 1]),
        "dissipated_polymers_pNnm": float(res.energy["dissipated_polymers"][i, k - 1]),
        "peak_interface_force_pN": float(np.max(res.interface_force[i, :k])),
        "peak_spring_force_pN": float(np.max(res.spring_force[i, :k])),
        "switch_time_s": float(res.switch_time[i]),
        "break_time_s": float(res.break_time[i]),
        "end_time_s": float(res.time[i, k - 1]),
        "blocks_detached": int(np.sum(np.isfinite(np.asarray(res.block_detach_time[i])))),
        "quasistatic_trial_steps": int(res.stats["trial_steps"][i]),
        "dynamic_trial_steps": int(res.stats["dynamic_trial_steps"][i])
        if "dynamic_trial_steps" in res.stats
        else 0,
        "dynamic_equilibrium_steps": int(res.stats["dynamic_equilibrium_steps"][i])
        if "dynamic_equilibrium_steps" in res.stats
        else 0,
        "balance_error_rel": float(
            abs(res.energy["balance_error"][i, k - 1]) / res.energy["external_work"][i, k - 1]
        ),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--densities", default="5,10,15,20,25", help="D values, polymers/nm")
    ap.add_argument("--mineralizations", default="0,0.25,0.5,0.75,1", help="φ values")
    ap.add_argument("--seed", type=int, default=0, help="one population per run, same seed")
    ap.add_argument("--out", default="results/failure_map")
    args = ap.parse_args(argv)
    dens = [float(v) for v in args.densities.split(",")]
    mins = [float(v) for v in args.mineralizations.split(",")]
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    grid = [(d, m) for m in mins for d in dens]
    configs = [config(d, m) for d, m in grid]
    keys = jax.numpy.stack([jax.random.PRNGKey(args.seed)] * len(grid))
    t0 = time.perf_counter()
    res = sb.simulate_batch(configs, keys, progress=True)
    wall = time.perf_counter() - t0

    rows = []
    for i, ((d, m), c) in enumerate(zip(grid, configs, strict=True)):
        mode, nums = classify(res, i)
        rows.append(
            {
                "density_per_nm": d,
                "mineralization": m,
                "mode": mode,
                "yield_force_pN": float(c.fibril.yield_force),
                **nums,
            }
        )
    with (out / "failure_map.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    stats = {k: int(np.max(np.asarray(v))) for k, v in res.stats.items()}
    (out / "failure_map.json").write_text(
        json.dumps({"wall_s": wall, "runs": len(grid), "stats_max": stats, "rows": rows}, indent=1)
    )

    fig, (ax_a, ax_b) = plotting.figure(1, 2, figsize=(11, 4.3))
    colour = dict(zip(MODES, ("tab:blue", "tab:red", "tab:purple", "tab:gray"), strict=True))
    marker = dict(zip(MODES, ("o", "X", "D", "s"), strict=True))
    for mode in MODES:
        pts = [(r["density_per_nm"], r["mineralization"]) for r in rows if r["mode"] == mode]
        if pts:
            x, y = zip(*pts, strict=True)
            ax_a.scatter(x, y, s=160, c=colour[mode], marker=marker[mode], label=mode)
    # where the elastic chain's largest spring force would reach the yield force
    phi = np.linspace(0, 1, 50)
    per_d = np.mean(
        [r["peak_spring_force_pN"] / r["density_per_nm"] for r in rows if r["mode"] == MODES[0]]
        or [np.nan]
    )
    yf = np.array([float(config(10.0, p).fibril.yield_force) for p in phi])
    ax_a.plot(
        yf / per_d, phi, "k--", lw=0.8, label="peak spring force = yield (interface runs' slope)"
    )
    ax_a.set_xlabel("polymer density D (1/nm)")
    ax_a.set_ylabel("mineralization φ")
    ax_a.set_title("failure mode")
    ax_a.legend(frameon=False, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)
    e = np.array([r["dissipated_pNnm"] for r in rows]).reshape(len(mins), len(dens))
    im = ax_b.imshow(
        e * 1e-6,
        origin="lower",
        aspect="auto",
        extent=(dens[0], dens[-1], mins[0], mins[-1]) if len(dens) > 1 and len(mins) > 1 else None,
        cmap="viridis",
    )
    fig.colorbar(im, ax=ax_b, label="dissipated energy (10⁶ pN·nm)")
    for r in rows:
        ax_b.scatter(
            r["density_per_nm"], r["mineralization"], c="w", marker=marker[r["mode"]], s=40
        )
    ax_b.set_xlabel("polymer density D (1/nm)")
    ax_b.set_ylabel("mineralization φ")
    ax_b.set_title("energy dissipated to failure")
    fig.tight_layout()
    fig.savefig(out / "failure_map.png", dpi=130)
    for r in rows:
        print(
            f"D = {r['density_per_nm']:5.1f}  φ = {r['mineralization']:4.2f}  {r['mode']:<39s}  "
            f"peak spring {r['peak_spring_force_pN'] * 1e-3:7.1f} kN / yield {r['yield_force_pN'] * 1e-3:6.1f} kN  "
            f"dissipated {r['dissipated_pNnm']:.4g} pN·nm (fibril {r['dissipated_fibril_pNnm']:.3g})  "
            f"balance {r['balance_error_rel']:.1e}  steps {r['quasistatic_trial_steps']} + "
            f"{r['dynamic_trial_steps']} ({r['dynamic_equilibrium_steps']} equilibrium)"
        )
    print(f"{len(grid)} runs in one batch: {wall:.1f} s wall; stats (max over runs): {stats}")


if __name__ == "__main__":
    main()
