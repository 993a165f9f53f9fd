"""Inspect the real AFM curves: peaks, rupture forces, contour-length increments
and the standard per-peak WLC fit (docs/afm.md). Prints the figures quoted there
and writes afm_inspect.png (a few curves with detected peaks and per-peak WLC
overlays) and dlc_hist.png to the output folder.

    python experiments/afm_inspect.py [--data ../shared/data/afm/fodis] [--out results/afm_inspect]
"""

import argparse
import pathlib
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import sbhl_jax as sb  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]


def summarise(label, prepared, fit):
    n_peaks = np.array([len(p.peaks) for p in prepared.curves])
    forces = np.concatenate([p.peaks.force for p in prepared.curves])
    dlc = np.concatenate([p.peaks.delta_contour_length for p in prepared.curves])
    lc_last = np.array([p.peaks.contour_length[-1] for p in prepared.curves])
    print(f"\n== {label}: {prepared.n_curves} curves")
    print(f"curves with peaks: {len(prepared.curves)}, skipped (no peak): {prepared.n_skipped}")
    print(
        "baseline unreliable (too few samples past the last rupture):",
        sum(not p.baseline_ok for p in prepared.curves),
    )
    print(
        f"peaks per curve: mean {n_peaks.mean():.2f}, median {np.median(n_peaks):.0f}, "
        f"range {n_peaks.min()}-{n_peaks.max()}; histogram {np.bincount(n_peaks).tolist()}"
    )
    print(
        f"noise sigma: median {np.median([p.noise for p in prepared.curves]):.2f} pN; "
        f"contact at raw extension {np.percentile([p.contact_extension for p in prepared.curves], [5, 50, 95]).round(1).tolist()} nm (5/50/95 %)"
    )
    print(
        f"rupture force: {forces.min():.1f} to {forces.max():.1f} pN, "
        f"median {np.median(forces):.1f}, 5/95 % {np.percentile(forces, [5, 95]).round(1).tolist()}"
    )
    print(
        f"last peak Lc (detachment): median {np.median(lc_last):.1f} nm, "
        f"5/95 % {np.percentile(lc_last, [5, 95]).round(1).tolist()}"
    )
    edges = np.arange(0.0, 105.0, 5.0)
    hist, _ = np.histogram(dlc, bins=edges)
    print(
        f"dLc between successive peaks ({dlc.size}): median {np.median(dlc):.1f} nm, "
        f"25/75 % {np.percentile(dlc, [25, 75]).round(1).tolist()}, "
        f"{(dlc > 100).sum()} above 100 nm"
    )
    print("dLc histogram, 5 nm bins from 0:", hist.tolist())
    print(
        f"per-peak WLC fit: {len(fit)} branches ({fit.n_skipped} too short), "
        f"{fit.n_params} parameters, residual RMS {fit.rms_total:.2f} pN over "
        f"{fit.n_points.sum()} samples; per-branch RMS median {np.median(fit.rms):.2f} pN"
    )
    print(
        f"fitted p: median {np.median(fit.persistence_length):.3f} nm, "
        f"25/75 % {np.percentile(fit.persistence_length, [25, 75]).round(3).tolist()}; "
        f"at the bounds (1e-3 or 1e3 nm): "
        f"{int(((fit.persistence_length < 2e-3) | (fit.persistence_length > 5e2)).sum())}"
    )
    return dlc


def plot_curves(prepared, fit, names, path, kT):
    fig, axes = plt.subplots(len(names), 1, figsize=(8, 2.6 * len(names)), sharex=False)
    for ax, name in zip(np.atleast_1d(axes), names, strict=True):
        pc = next(p for p in prepared.curves if p.name == name)
        ax.plot(pc.curve.extension, pc.curve.force, lw=0.4, color="0.65", label="data")
        ax.plot(pc.curve.extension, pc.smoothed_force, lw=0.8, color="C0", label="smoothed")
        rows = [k for k, c in enumerate(fit.curve) if c == name]
        for k in rows:
            j = int(fit.peak[k])
            x, _ = pc.branch(j)
            xs = np.linspace(max(x.min(), 0.0), x.max(), 200)
            ax.plot(
                xs,
                sb.afm.marko_siggia(xs, fit.persistence_length[k], fit.contour_length[k], kT),
                color="C3",
                lw=1.0,
                label="per-peak WLC" if k == rows[0] else None,
            )
        ax.plot(pc.peaks.extension, pc.peaks.force, "kv", ms=5, label="rupture peaks")
        lc = ", ".join(f"{v:.0f}" for v in pc.peaks.contour_length)
        ax.set_title(f"{name}: Lc = {lc} nm", fontsize=9)
        ax.set_ylabel("force (pN)")
        top = max(60.0, 1.15 * float(pc.peaks.force.max()))
        ax.set_ylim(-4 * pc.noise, top)
        ax.set_xlim(-5, min(pc.curve.extension.max(), 1.3 * pc.peaks.extension.max() + 20))
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="upper left")
    np.atleast_1d(axes)[-1].set_xlabel("extension from contact (nm)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "afm" / "fodis"))
    ap.add_argument("--out", default="results/afm_inspect")
    ap.add_argument("--persistence-length", type=float, default=0.4, help="nm, for Lc")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = pathlib.Path(args.data)
    settings = sb.afm.Preprocessing(persistence_length=args.persistence_length)

    groups = {
        "CNGA1 (Fodis)": sb.load_afm(data / "CNGA1_104_selected.txt"),
        "JPK exports": sb.load_afm(sorted(data.glob("jpk-force-save-*.txt"))),
    }
    dlcs = {}
    for label, curves in groups.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # counted in the summary instead
            prepared = sb.afm.prepare_curves(curves, settings)
        fit = sb.afm.fit_per_peak(prepared.curves, kT=settings.kT, persistence_length=0.4)
        dlcs[label] = summarise(label, prepared, fit)
        stem = "cnga1" if label.startswith("CNGA1") else "jpk"
        names = [p.name for p in prepared.curves[:3]]
        plot_curves(prepared, fit, names, out / f"afm_inspect_{stem}.png", settings.kT)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.hist(dlcs["CNGA1 (Fodis)"], bins=np.arange(0, 105, 2.5), color="C0")
    ax.set_xlabel("ΔLc between successive peaks (nm)")
    ax.set_ylabel("count")
    ax.set_title(f"CNGA1, p = {settings.persistence_length} nm", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "dlc_hist.png", dpi=110)
    print(f"\nwrote {out}/afm_inspect_cnga1.png, afm_inspect_jpk.png, dlc_hist.png")


if __name__ == "__main__":
    main()
