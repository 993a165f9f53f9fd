"""Figs. 11-12: failure by fibril breakage (SPEC 10, T6), unmineralized fibril, D = 25/nm.

The quasistatic run switches to the Newmark solver when the first spring reaches
(1 - δ) ε_y; the dynamic phase follows the first spring through yield to failure
and `settle_time` beyond.

    python experiments/fig11_12_fibril_breakage.py [--out results/fig11_12]
    python experiments/fig11_12_fibril_breakage.py --reduced    # 10 thin blocks, minutes

Fig. 11: displacement of blocks 1-5 vs time after the switch (ns).
Fig. 12: force vs extension of springs 0-4, and polymer force vs extension of blocks 0-4.
Writes fig11.png, fig12.png, fig11_12_curves.csv (dynamic rows) and fig11_12.json
(switch and failure times, the largest force of each spring, detached blocks, the
energy balance, step counts and the wall time of each phase).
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
from sbhl_jax.params import DynamicParams  # noqa: E402
from sbhl_jax.study import plotting  # noqa: E402


def config(reduced: bool) -> sb.ChainConfig:
    if reduced:
        # a thin fibril (yield force 0.12 µN) on a layer that holds more: same mechanism
        fibril = sb.FibrilParams(n_blocks=10, length=200.0, mineralization=0.0, side=20.0)
        population = sb.PopulationParams(density=12.0, n_bonds=2)
    else:
        fibril = sb.FibrilParams(mineralization=0.0)
        population = sb.PopulationParams(density=25.0, n_bonds=8)
    return sb.ChainConfig(
        fibril=fibril,
        population=population,
        dynamic=DynamicParams(
            # a few periods of the recoil after the failure (2π sqrt(m/k) ≈ 0.1-1 ns)
            settle_time=5e-9,
            output_interval=1e-11,
            output_rows=8000,
        ),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--reduced", action="store_true", help="10 thin blocks (minutes, not hours)")
    ap.add_argument("--out", default=None, help="output folder (default: results/fig11_12)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out or "results/fig11_12" + ("_reduced" if args.reduced else ""))
    out.mkdir(parents=True, exist_ok=True)
    cfg = config(args.reduced)

    t0 = time.perf_counter()
    res = sb.simulate(cfg, jax.random.PRNGKey(args.seed), progress=True)
    wall = time.perf_counter() - t0
    k = int(res.n_outputs)
    mode = np.asarray(res.mode[:k])
    t = np.asarray(res.time[:k])
    u = np.asarray(res.block_displacement[:k])
    s = np.asarray(res.spring_force[:k])
    t_switch, t_break = float(res.switch_time), float(res.break_time)
    dyn = mode == 1
    a = float(cfg.fibril.block_length)
    strain = (u[:, :-1] - u[:, 1:]) / a
    f_poly = np.asarray(res.polymer_force[:k])

    fig, (ax, ax_z) = plotting.figure(1, 2, figsize=(10, 4))
    for i in range(1, 6):
        ax.plot((t[dyn] - t_switch) * 1e6, u[dyn, i], lw=0.9, label=f"block {i}")
    ax.set_xlabel("time after the switch (µs)")
    ax.set_ylabel("displacement (nm)")
    ax.legend(frameon=False, fontsize=7)
    if np.isfinite(t_break):
        # (b) the failure itself, in ns (the paper's Fig. 11b)
        near = dyn & (t >= t_break - 0.5e-9)
        for i in range(1, 6):
            ax_z.plot((t[near] - t_break) * 1e9, u[near, i], lw=0.9, label=f"block {i}")
        ax_z.set_xlabel("time after spring 0 fails (ns)")
        ax_z.set_ylabel("displacement (nm)")
    plotting.save(fig, out / "fig11.png")

    fig, (ax_s, ax_p) = plotting.figure(1, 2, figsize=(10, 4))
    for j in range(5):
        ax_s.plot(strain[:, j] * a, s[:, j] * 1e-6, lw=0.9, label=f"spring {j}")
        ax_p.plot(u[dyn, j + 1], f_poly[dyn, j + 1] * 1e-3, lw=0.9, label=f"block {j + 1}")
    ax_s.axhline(float(cfg.fibril.yield_force) * 1e-6, color="0.5", ls=":", lw=0.8)
    ax_s.set_xlabel("spring extension (nm)")
    ax_s.set_ylabel("spring force (µN)")
    ax_p.set_xlabel("block displacement = polymer extension (nm)")
    ax_p.set_ylabel("polymer force of the block (nN)")
    for axx in (ax_s, ax_p):
        axx.legend(frameon=False, fontsize=7)
    plotting.save(fig, out / "fig12.png")

    with (out / "fig11_12_curves.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            ["time_s", "mode"]
            + [f"u{i}_nm" for i in range(6)]
            + [f"s{j}_pN" for j in range(5)]
            + [f"fp{i}_pN" for i in range(5)]
        )
        for r in range(k):
            w.writerow([t[r], mode[r]] + list(u[r, :6]) + list(s[r, :5]) + list(f_poly[r, :5]))
    e = {key: float(np.asarray(v)[k - 1]) for key, v in res.energy.items()}
    summary = {
        "reduced": args.reduced,
        "seed": args.seed,
        "result": int(res.result),
        "dynamic_result": int(res.dynamic_result),
        "ending": sb.ENDINGS(int(res.ending)).name,
        "switch_time_s": t_switch,
        "break_time_s": t_break,
        "largest_spring_force_pN": [float(v) for v in s.max(axis=0)[:10]],
        "yield_force_pN": float(cfg.fibril.yield_force),
        "springs_past_yield": [
            int(j) for j in np.nonzero(s.max(axis=0) >= 0.999 * float(cfg.fibril.yield_force))[0]
        ],
        "detached_blocks": int(np.sum(np.isfinite(np.asarray(res.block_detach_time)))),
        "energy_final_pN_nm": e,
        "balance_error_relative": e["balance_error"] / e["external_work"],
        "stats": {key: np.asarray(v).item() for key, v in res.stats.items()},
        "wall_s": wall,
    }
    (out / "fig11_12.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
