"""Figures and tables of pulling experiments (matplotlib's object API: no display, no
pyplot)."""

from __future__ import annotations

import csv
import pathlib

import numpy as np

SPEED_COLOURS = {1e2: "tab:green", 1e3: "tab:blue", 1e4: "tab:red"}


def plot_force_extension(ax, results, labels, colours=None, unit="pN"):
    """Draw force vs extension of several `PullResult`s on one axis."""
    for i, (res, label) in enumerate(zip(results, labels, strict=False)):
        c = None if colours is None else colours[i]
        scale = 1.0 if unit == "pN" else 1e-3
        ax.plot(
            np.asarray(res.extension), np.asarray(res.force) * scale, lw=0.9, label=label, color=c
        )
    ax.set_xlabel("extension (nm)")
    ax.set_ylabel(f"force ({unit})")
    ax.legend(frameon=False, fontsize=8)


def write_curves_csv(path, results, labels, label_name="speed_nm_per_s"):
    """Long-format CSV: label, time_s, extension_nm, force_pN, n_attached."""
    path = pathlib.Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([label_name, "time_s", "extension_nm", "force_pN", "n_attached"])
        for res, label in zip(results, labels, strict=False):
            for row in zip(
                np.asarray(res.time),
                np.asarray(res.extension),
                np.asarray(res.force),
                np.asarray(res.n_attached),
                strict=False,
            ):
                w.writerow([label, f"{row[0]:.9g}", f"{row[1]:.9g}", f"{row[2]:.9g}", int(row[3])])


def write_events_csv(path, results, labels, label_name="speed_nm_per_s"):
    """One row per rupture: label, time_s, extension_nm, force_pN (just before), kind, polymer."""
    path = pathlib.Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([label_name, "time_s", "extension_nm", "force_pN", "kind", "polymer"])
        for res, label in zip(results, labels, strict=False):
            ev = res.events.flat()
            for t, x, f, k, p in zip(
                ev["time"], ev["extension"], ev["force"], ev["kind"], ev["polymer"], strict=False
            ):
                w.writerow([label, f"{t:.9g}", f"{x:.9g}", f"{f:.9g}", k, int(p)])


def save(fig, path):
    """Write `fig` to `path` (its format from the suffix, 150 dpi); returns the path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150, bbox_inches="tight")
    return path


def figure(*args, figsize=None, **kwargs):
    """(figure, axes) as `pyplot.subplots(*args, **kwargs)` gives them, on a figure of its
    own: matplotlib's `Figure`, drawn by Agg when saved. pyplot is left alone: the
    process's backend stays the user's (a notebook's inline plots keep working after a
    run directory is drawn), and no figure is kept open in pyplot's registry."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(*args, **kwargs)
