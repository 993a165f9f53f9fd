"""How the crack grows in fibrils of 1 µm and 2 µm (docs/model/crack_growth.md).

    python experiments/crack_growth.py [--seeds 2] [--out results/crack_growth]

The paper's Fig. 6 case (D = 25/nm, N = 8, φ = 1) with 50 blocks (1 µm) and 100 blocks
(2 µm) of 20 nm, seeds 0, 1, ...: crack length against time, the local speed against
crack length, the interface force against time and the wake stretch F(c)·c/EA against
crack length (crack_growth.png), and per run the crack metrics beside the wake-controlled
speed V0·EA/F_init and the load-transfer length sqrt(2·EA·slip/f) (crack_growth.json,
and a table printed in Markdown). slip is the pulled end's travel from the peak
interface force to the loss of the last polymer, f the peak traction f_avg.
"""

import argparse
import json
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402
from sbhl_jax.study.metrics import exact_crack_jumps  # noqa: E402

CHAINS = ((50, 1000.0), (100, 2000.0))  # blocks, fibril length nm
PROFILE_AT = np.arange(100.0, 1001.0, 100.0)  # crack lengths (nm) the profile is printed at
COLUMNS = (
    ("initiation_time", "s"),
    ("f_init", "pN"),
    ("window_speed", "nm/s"),
    ("wake_speed", "nm/s"),
    ("wake_ratio", ""),
    ("stable_speed", "nm/s"),
    ("stable_acceleration", ""),
    ("critical_length", "nm"),
    ("critical_length_wake", "nm"),
    ("wake_stretch_max", "nm"),
    ("slip", "nm"),
    ("transfer_length", "nm"),
)


def one_run(n_blocks, length, seed):
    cfg = sb.ChainConfig(fibril=sb.FibrilParams(n_blocks=n_blocks, length=length))
    t0 = time.perf_counter()
    res = sb.simulate(cfg, jax.random.PRNGKey(seed))
    wall = time.perf_counter() - t0
    m = sb.crack_metrics(res, config=cfg)
    ea = float(cfg.fibril.modulus) * float(cfg.fibril.area)
    slip = m["edge_displacement_at_failure"] - m["edge_displacement_at_peak"]
    row = {name: m[name] for name, _ in COLUMNS if name in m}  # wake_speed among them
    c, v = m["speed_profile"]
    row.update(
        profile={f"{x:g}": float(v[np.argmin(np.abs(c - x))]) for x in PROFILE_AT if x <= c[-1]},
        f_init=m["initiation_force"],
        slip=slip,
        transfer_length=float(np.sqrt(2 * ea * slip / m["peak_f_avg"])),
        length=length,
        seed=seed,
        wall_s=wall,
    )
    return res, m, ea, row


def draw(runs, out):
    fig, ((ax_c, ax_v), (ax_f, ax_w)) = plt.subplots(2, 2, figsize=(11, 7.5))
    for i, (res, m, ea, row) in enumerate(runs):
        label = f"{row['length'] / 1000:g} µm, seed {row['seed']}"
        style = {"color": f"C{i}", "lw": 1.1}
        k = int(res.n_outputs)
        t, force = np.asarray(res.time)[:k], np.asarray(res.interface_force)[:k]
        t_j, c_j = exact_crack_jumps(res.block_detach_time, res.block_length)
        ax_c.step(t_j, c_j, where="post", label=label, **style)
        c, v = m["speed_profile"]
        ax_v.semilogy(c, v / 1e3, **style)
        ax_v.axhline(row["wake_speed"] / 1e3, ls=":", **style)
        ax_f.plot(t, force / 1e6, **style)
        ax_f.axvline(row["initiation_time"], ls=":", **style)
        arrivals = np.maximum.accumulate(np.asarray(res.block_detach_time))
        c_all = res.block_length * (np.arange(len(arrivals)) + 1.0)
        ok = np.isfinite(arrivals)
        ax_w.plot(c_all[ok], np.interp(arrivals[ok], t, force) * c_all[ok] / ea, **style)
    ax_c.set(xlabel="time (s)", ylabel="crack length (nm)")
    ax_c.legend(frameon=False, fontsize=8)
    # arrivals of blocks that detach together make the local speed unbounded: clipped
    ax_v.set_ylim(10, 1e7)
    ax_v.set(xlabel="crack length (nm)", ylabel="local speed ±50 nm (µm/s); dotted V0·EA/F_init")
    ax_f.set(xlabel="time (s)", ylabel="interface force (µN); dotted: initiation")
    ax_w.set(xlabel="crack length (nm)", ylabel="wake stretch F(c)·c/EA (nm)")
    fig.tight_layout()
    fig.savefig(out / "crack_growth.png", dpi=130)


def table(rows) -> str:
    head = "| L | seed | " + " | ".join(f"{n} ({u})" if u else n for n, u in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for r in rows:
        cells = " | ".join(f"{r[n]:.4g}" for n, _ in COLUMNS)
        lines.append(f"| {r['length'] / 1000:g} µm | {r['seed']} | {cells} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--out", default="results/crack_growth")
    args = ap.parse_args()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = [one_run(n, length, s) for n, length in CHAINS for s in range(args.seeds)]
    rows = [r[3] for r in runs]
    draw(runs, out)
    (out / "crack_growth.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(table(rows))
    print("\nlocal speed (µm/s, ±50 nm) at crack length (nm):")
    for r in rows:
        at = ", ".join(f"{c}: {v / 1e3:.3g}" for c, v in r["profile"].items())
        print(f"{r['length'] / 1000:g} µm, seed {r['seed']}: {at}")
    print(f"wrote {out / 'crack_growth.png'} and {out / 'crack_growth.json'}")


if __name__ == "__main__":
    main()
