"""Run directories: what a command-line run leaves on disk, and redrawing from it.

A run directory holds
- `config.toml`: the resolved config (a run file that rebuilds it),
- `run.json`: kind, package version, git commit (when there is one), seeds,
  command line, fingerprint, timings (s) and status,
- `results.npz`: every array of the results, runs stacked on a leading seed axis
  (dict fields flattened as `energy.<name>`, `stats.<name>`),
- `metrics.json`: SPEC 8's scalar metrics per seed with their mean and std
  (NaN written as null),
- PNG figures, redrawn by `report` from `results.npz` alone.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import numpy as np

from .._version import __version__
from ..outcome import ENDINGS
from ..polymer.pull import EventLog, PullResult
from ..runs import runfile
from ..runs.runfile import tomllib
from ..runs.simulate import SimulationResult
from . import plotting
from .metrics import SCALAR_METRICS as SCALARS
from .metrics import crack_metrics, exact_crack_jumps

UNITS = {
    "initiation_time": "s",
    "stable_speed": "nm/s",
    "critical_length": "nm",
    "critical_time": "s",
    "peak_f_avg": "pN/nm",
    "edge_displacement_at_peak": "nm",
    "edge_displacement_at_failure": "nm",
    "energy_dissipated": "pN·nm",
    "energy_dissipated_critical": "pN·nm",
    "initiation_toughness": "pN·nm",
    "instability_time": "s",
    "window_speed": "nm/s",
    "wake_ratio": "1",
    "critical_length_wake": "nm",
    "stable_acceleration": "1",
}


class RunDirError(ValueError):
    """A run directory that is missing, incomplete or of another kind."""


class FailedRunError(RunDirError):
    """A run directory whose run failed (run.json says why): `sbhl report` exits 1 on it."""


# ---------------------------------------------------------------------------- files


def write_atomic(path, data: bytes | str):
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def write_json(path, obj):
    write_atomic(path, json.dumps(_jsonable(obj), indent=2) + "\n")


def read_json(path):
    return json.loads(pathlib.Path(path).read_text())


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic | np.ndarray) and np.ndim(x) == 0:
        x = x.item()
    if isinstance(x, float) and not np.isfinite(x):
        return None  # standard JSON has no NaN
    return x


def save_npz(path, arrays: dict):
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def load_npz(path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def git_commit() -> dict:
    """Commit and dirty flag of the source checkout the package runs from (None if none)."""
    root = pathlib.Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if head.returncode != 0:
            return {"commit": None, "dirty": None}
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        return {"commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def provenance(argv) -> dict:
    import jax

    return {
        "package_version": __version__,
        "git": git_commit(),
        "command": ["sbhl", *argv],
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "platform": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


# ---------------------------------------------------------------------------- results


def result_arrays(res) -> dict:
    """Every array field of a `SimulationResult` or `PullResult` as numpy (dicts flattened)."""
    out = {}
    for f in dataclasses.fields(res):
        v = getattr(res, f.name)
        if v is None or f.metadata.get("static", False):
            continue
        if isinstance(v, dict):
            out.update({f"{f.name}.{k}": np.asarray(a) for k, a in v.items()})
        elif isinstance(v, EventLog):
            out.update(
                {f"events.{g.name}": np.asarray(getattr(v, g.name)) for g in dataclasses.fields(v)}
            )
        else:
            out[f.name] = np.asarray(v)
    return out


def stack(results: list[dict]) -> dict:
    """Per-seed array dicts stacked on a leading seed axis.

    Pull results are trimmed to their own number of steps, which differs from seed to
    seed: shorter ones are padded at the end (NaN, or 0 for integers), past `n_steps`,
    where no reader looks."""
    out = {}
    for k in results[0]:
        arrays = [np.asarray(r[k]) for r in results]
        if arrays[0].ndim and len({a.shape for a in arrays}) > 1:
            n = max(a.shape[0] for a in arrays)
            fill = {"f": np.nan, "c": np.nan}.get(arrays[0].dtype.kind, 0)
            arrays = [
                np.concatenate([a, np.full((n - a.shape[0], *a.shape[1:]), fill, a.dtype)])
                for a in arrays
            ]
        out[k] = np.stack(arrays)
    return out


def simulation_result(arrays: dict, fibril_length: float, block_length: float) -> SimulationResult:
    """A `SimulationResult` (numpy leaves) rebuilt from `result_arrays` output."""
    fields = {}
    for k, v in arrays.items():
        head, _, tail = k.partition(".")
        if tail:
            fields.setdefault(head, {})[tail] = v
        else:
            fields[k] = v
    return SimulationResult(**fields, fibril_length=fibril_length, block_length=block_length)


def pull_result(arrays: dict) -> PullResult:
    ev = {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith("events.")}
    rest = {k: v for k, v in arrays.items() if not k.startswith("events.")}
    return PullResult(**rest, events=EventLog(**ev))


def index(tree, i):
    import jax

    return jax.tree.map(lambda a: a[i], tree)


def scalar_metrics(res, kappa=3.0, window=1, method="breakpoint", config=None) -> dict:
    """The `SCALARS` of one run, its dynamic onset, whether its stable regime is linear,
    and its ending; `config` (the run's `ChainConfig`) gives the wake ratio."""
    m = crack_metrics(res, kappa=kappa, window=window, method=method, config=config)
    out = {k: m[k] for k in SCALARS}
    out["dynamic_onset"] = m["dynamic_onset"]
    out["stable_linear"] = m["stable_linear"]
    ending = getattr(res, "ending", None)
    # how the run ended (ENDINGS); run folders written before it existed have none
    out["ending"] = None if ending is None else ENDINGS(int(np.asarray(ending))).name
    return out


def summarise(rows: list[dict]) -> dict:
    """Mean and std over runs of each scalar metric (NaN runs left out, counted)."""
    out = {}
    for k in SCALARS:
        vals = np.array([np.nan if r[k] is None else r[k] for r in rows], float)
        ok = np.isfinite(vals)
        out[k] = {
            "mean": float(np.mean(vals[ok])) if ok.any() else None,
            "std": float(np.std(vals[ok])) if ok.any() else None,
            "n": int(ok.sum()),
            "unit": UNITS[k],
        }
    return out


# ---------------------------------------------------------------------------- figures


#: Line styles that tell seeds apart where their curves overlap (colour alone hides one
#: seed's curve exactly under another's).
SEED_STYLES = ("-", "--", "-.", ":")


def draw_simulation(out, res: SimulationResult, seeds, title: str = "") -> list[pathlib.Path]:
    """crack length vs time, f_avg vs edge displacement, energies vs time (one line per seed)."""
    fig, (ax_c, ax_f, ax_e) = plotting.figure(1, 3, figsize=(14, 4.3))
    for i, seed in enumerate(seeds):
        r = index(res, i)
        k = int(r.n_outputs)
        t = np.asarray(r.time)[:k]
        t_j, c_j = exact_crack_jumps(r.block_detach_time, r.block_length)
        style = {"color": f"C{i % 10}", "ls": SEED_STYLES[i % len(SEED_STYLES)], "alpha": 0.8}
        ax_c.step(
            np.concatenate([[0.0], t_j]),
            np.concatenate([[0.0], c_j]),
            where="post",
            lw=1.1,
            label=f"seed {seed}",
            **style,
        )
        ax_f.plot(np.asarray(r.edge_displacement)[:k], np.asarray(r.f_avg)[:k], lw=1.1, **style)
        # here the line style says work or dissipated; the seeds differ by colour (and alpha)
        ax_e.plot(
            t, np.asarray(r.energy["external_work"])[:k], lw=1.1, color=f"C{i % 10}", alpha=0.8
        )
        ax_e.plot(
            t,
            np.asarray(r.energy["dissipated"])[:k],
            lw=1.1,
            ls="--",
            color=f"C{i % 10}",
            alpha=0.8,
        )
    ax_c.set_xlabel("time (s)")
    ax_c.set_ylabel("crack length (nm)")
    ax_c.legend(frameon=False, fontsize=7)
    ax_f.set_xlabel("edge displacement (nm)")
    ax_f.set_ylabel("f_avg (pN/nm)")
    ax_e.set_xlabel("time (s)")
    ax_e.set_ylabel("energy (pN·nm): work —, dissipated --")
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return [plotting.save(fig, pathlib.Path(out) / "simulation.png")]


def run_config(run_dir):
    """The `ChainConfig` a chain run's folder holds (config.toml); None where it cannot be
    rebuilt from it (no such file, or one this version does not read)."""
    path = pathlib.Path(run_dir) / "config.toml"
    if not path.is_file():
        return None
    try:
        return runfile.build("simulate", "paper", files=[path])
    except (OSError, ValueError, TypeError):
        return None


def case_title(run_dir, info) -> str:
    """What a chain run computed, for its figure's title: preset, chain, layer, seeds."""
    path = pathlib.Path(run_dir) / "config.toml"
    try:
        c = tomllib.loads(path.read_text())
    except (OSError, ValueError):
        c = {}
    fib, pop = c.get("fibril", {}), c.get("population", {})
    seeds = info.get("seeds", [])
    seed_text = (
        f"seed {seeds[0]}" if len(seeds) == 1 else f"seeds {seeds[0]}-{seeds[-1]}" if seeds else ""
    )
    parts = [
        f"{fib.get('n_blocks', '?')} blocks of {fib.get('length', float('nan')) / fib.get('n_blocks', 1):.4g} nm",
        f"D = {pop.get('density', '?')}/nm",
        f"N = {pop.get('n_bonds', '?')}",
        f"φ = {fib.get('mineralization', '?')}",
        str(c.get("thresholds", "deterministic")),
        seed_text,
    ]
    return f"sbhl {info.get('kind', 'simulate')} (preset {info.get('preset', '?')}): " + ", ".join(
        p for p in parts if p
    )


def draw_pull(out, res: PullResult, seeds) -> list[pathlib.Path]:
    fig, ax = plotting.figure(figsize=(6, 4))
    for i, seed in enumerate(seeds):
        r = index(res, i)
        k = int(r.n_steps)
        ax.plot(np.asarray(r.extension)[:k], np.asarray(r.force)[:k], lw=0.9, label=f"seed {seed}")
    ax.set_xlabel("extension (nm)")
    ax.set_ylabel("force (pN, summed over polymers)")
    ax.legend(frameon=False, fontsize=7)
    return [plotting.save(fig, pathlib.Path(out) / "pull.png")]


SWEEP_PANELS = ("stable_speed", "critical_length", "peak_f_avg", "energy_dissipated")

#: Units of the parameters a sweep is usually over (run-file units: nm, pN, s).
PARAM_UNITS = {
    "population.density": "polymers/nm",
    "population.n_bonds": "bonds per polymer",
    "population.lc_min": "nm",
    "population.lc_max": "nm",
    "population.hidden_coeff": "-",
    "fibril.mineralization": "φ, 0 to 1",
    "fibril.length": "nm",
    "fibril.n_blocks": "blocks",
    "fibril.side": "nm",
    "fibril.yield_strain": "-",
    "fibril.modulus_unmineralized": "pN/nm²",
    "fibril.modulus_mineralized": "pN/nm²",
    "loading.speed": "nm/s",
    "loading.duration": "s",
    "polymer.kT": "pN·nm",
    "polymer.persistence_length": "nm",
    "polymer.alpha0": "1/s",
    "polymer.beta0": "1/s",
    "polymer.alpha_end": "1/s",
    "polymer.dx_break": "nm",
    "polymer.dx_form": "nm",
    "polymer.dx_end": "nm",
}


def param_label(param: str) -> str:
    unit = PARAM_UNITS.get(param)
    return f"{param} ({unit})" if unit else f"{param} (run-file units: nm, pN, s)"


def draw_sweep(out, param: str, values, rows_by_value) -> list[pathlib.Path]:
    """Mean ± std over seeds of four metrics vs the swept value; a point computed from fewer
    seeds than the run has (a metric undefined for some of them) is hollow, with its n."""
    fig, axes = plotting.figure(1, len(SWEEP_PANELS), figsize=(4 * len(SWEEP_PANELS), 3.8))
    x = np.asarray(values, float)
    n_seeds = len(rows_by_value[0])
    for ax, key in zip(axes, SWEEP_PANELS, strict=True):
        s = [summarise(rows)[key] for rows in rows_by_value]
        mean = np.array([np.nan if d["mean"] is None else d["mean"] for d in s])
        std = np.array([np.nan if d["std"] is None else d["std"] for d in s])
        n = np.array([d["n"] for d in s])
        ax.errorbar(x, mean, yerr=std, marker="o", capsize=3, color="tab:red")
        fewer = (n < n_seeds) & np.isfinite(mean)
        if fewer.any():
            ax.plot(
                x[fewer],
                mean[fewer],
                "o",
                mfc="white",
                mec="tab:red",
                ms=8,
                zorder=3,
                label="fewer seeds",
            )
            for xi, yi, ni in zip(x[fewer], mean[fewer], n[fewer], strict=True):
                ax.annotate(
                    f"n = {ni}", (xi, yi), textcoords="offset points", xytext=(4, 6), fontsize=7
                )
            ax.legend(frameon=False, fontsize=7)
        ax.set_xlabel(param_label(param))
        ax.set_ylabel(f"{key} ({UNITS[key]})")
    fig.suptitle(f"mean ± std over {n_seeds} seeds (hollow: over fewer, n shown)")
    fig.tight_layout()
    return [plotting.save(fig, pathlib.Path(out) / "sweep.png")]


# ---------------------------------------------------------------------------- report


def metrics_of_simulation(res, seeds, kappa, window, method="breakpoint", config=None) -> dict:
    rows = [scalar_metrics(index(res, i), kappa, window, method, config) for i in range(len(seeds))]
    return {
        "method": method,
        "kappa": kappa,
        "window": window,
        "per_seed": dict(zip(map(str, seeds), rows, strict=True)),
        "summary": summarise(rows),
    }


#: The metrics `sbhl report` prints for a chain run.
REPORTED = (
    "initiation_time",
    "stable_speed",
    "critical_length",
    "peak_f_avg",
    "energy_dissipated",
    "window_speed",
    "wake_ratio",
    "critical_length_wake",
    "stable_acceleration",
)
#: Below this wake ratio the report says the fibril's compliance does not pace the crack.
WAKE_RATIO_LOW = 0.5


def growth_notes(row) -> list[str]:
    """What the report says of a run whose stable regime accelerates or whose crack is not
    paced by the fibril's compliance (docs/model/crack_growth.md)."""
    notes = []
    if row["stable_linear"] is False:
        notes.append(
            f"the stable regime is not linear: its speed grows {row['stable_acceleration']:.3g}x "
            "from its first third to its last; quote window_speed, not stable_speed"
        )
    ratio = row["wake_ratio"]
    if ratio is not None and np.isfinite(ratio) and ratio < WAKE_RATIO_LOW:
        notes.append(
            f"wake ratio {ratio:.3g} < {WAKE_RATIO_LOW}: the interface fails nearly uniformly, "
            "the crack is not paced by the fibril's compliance"
        )
    return notes


def metrics_of_pull(res, seeds) -> dict:
    rows = {}
    for i, seed in enumerate(seeds):
        r = index(res, i)
        k = int(r.n_steps)
        ev = r.events.flat()
        sac = ev["kind"] == "sacrificial"
        rows[str(seed)] = {
            "peak_force": float(np.max(np.asarray(r.force)[:k])),  # pN
            "n_sacrificial_ruptures": int(sac.sum()),
            "n_end_ruptures": int((~sac).sum()),
            "mean_sacrificial_rupture_force": float(np.mean(ev["force"][sac]))
            if sac.any()
            else None,
            "mean_end_rupture_force": float(np.mean(ev["force"][~sac])) if (~sac).any() else None,
            "dissipated": float(np.asarray(r.dissipated)[k - 1]),  # pN·nm
            "final_extension": float(np.asarray(r.extension)[k - 1]),  # nm
        }
    return {"units": {"force": "pN", "dissipated": "pN·nm", "extension": "nm"}, "per_seed": rows}


def sweep_rows(run_dir, meta, kappa, window, method="breakpoint"):
    rows_by_value = []
    for i, _ in enumerate(meta["values"]):
        arrays = load_npz(pathlib.Path(run_dir) / "values" / f"{i}.npz")
        res = simulation_result(arrays, *meta["lengths"][i])
        rows_by_value.append(
            [
                scalar_metrics(index(res, j), kappa, window, method)
                for j in range(len(meta["seeds"]))
            ]
        )
    return rows_by_value


def write_sweep_tables(run_dir, meta, rows_by_value, kappa, window, method="breakpoint"):
    import csv

    run_dir = pathlib.Path(run_dir)
    with (run_dir / "sweep.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([meta["param"], "seed", *SCALARS, "dynamic_onset", "ending"])
        for v, rows in zip(meta["values"], rows_by_value, strict=True):
            for seed, r in zip(meta["seeds"], rows, strict=True):
                w.writerow([v, seed, *[r[k] for k in SCALARS], r["dynamic_onset"], r["ending"]])
    write_json(
        run_dir / "metrics.json",
        {
            "param": meta["param"],
            "method": method,
            "kappa": kappa,
            "window": window,
            "values": {
                str(v): summarise(rows)
                for v, rows in zip(meta["values"], rows_by_value, strict=True)
            },
        },
    )


def _summary_line(s: dict, unit: str) -> str:
    """ "mean ± std unit (n = N)" over seeds; one seed has no spread to show; a ratio
    (unit "1") no unit."""
    unit = "" if unit == "1" else f" {unit}"
    if s["n"] == 0:
        return "NaN in every seed"
    if s["n"] == 1:
        return f"{_fmt(s['mean'])}{unit}  (one seed)"
    return f"{_fmt(s['mean'])} ± {_fmt(s['std'])}{unit}  (n = {s['n']})"


def report(run_dir, kappa=3.0, window=1, stream=None, method="breakpoint") -> list[pathlib.Path]:
    """Recompute metrics and redraw the figures of a finished run directory (no re-run)."""
    stream = sys.stdout if stream is None else stream
    run_dir = pathlib.Path(run_dir)
    info_path = run_dir / "run.json"
    if not info_path.exists():
        raise RunDirError(f"{run_dir} is not a run directory (no run.json)")
    info = read_json(info_path)
    kind, status = info.get("kind"), info.get("status")
    if status == "failed":
        raise FailedRunError(
            f"{run_dir}: the {kind} run failed: {info.get('error', 'no reason recorded')}; "
            "nothing to report (run.json)"
        )
    if kind == "fit":
        return _report_fit(run_dir, info, stream)
    if status != "complete":
        how = (
            "continue it with the same command and --resume"
            if kind in ("simulate", "sweep")
            else "run it again with --overwrite"
        )
        raise RunDirError(f"{run_dir}: the {kind} run is {status!r}, not complete: {how}")
    seeds = info["seeds"]
    if kind == "simulate":
        res = simulation_result(load_npz(run_dir / "results.npz"), *info["lengths"])
        metrics = metrics_of_simulation(res, seeds, kappa, window, method, run_config(run_dir))
        write_json(run_dir / "metrics.json", metrics)
        pngs = draw_simulation(run_dir, res, seeds, case_title(run_dir, info))
        for k in REPORTED:
            stream.write(f"{k:>28}: {_summary_line(metrics['summary'][k], UNITS[k])}\n")
        for seed, row in metrics["per_seed"].items():
            for line in growth_notes(row):
                stream.write(f"seed {seed}: {line}\n")
            if row["ending"] is not None:
                stream.write(f"seed {seed} ended: {ENDINGS[row['ending']].message}\n")
    elif kind == "pull":
        res = pull_result(load_npz(run_dir / "results.npz"))
        metrics = metrics_of_pull(res, seeds)
        write_json(run_dir / "metrics.json", metrics)
        pngs = draw_pull(run_dir, res, seeds)
        for seed, r in metrics["per_seed"].items():
            stream.write(
                f"seed {seed}: peak {r['peak_force']:.4g} pN, {r['n_sacrificial_ruptures']} loop and "
                f"{r['n_end_ruptures']} end ruptures\n"
            )
    elif kind == "sweep":
        rows_by_value = sweep_rows(run_dir, info, kappa, window, method)
        write_sweep_tables(run_dir, info, rows_by_value, kappa, window, method)
        pngs = draw_sweep(run_dir, info["param"], info["values"], rows_by_value)
        for v, rows in zip(info["values"], rows_by_value, strict=True):
            s = summarise(rows)
            stream.write(
                f"{info['param']} = {v}: stable_speed {_fmt(s['stable_speed']['mean'])} nm/s, "
                f"critical_length {_fmt(s['critical_length']['mean'])} nm, "
                f"peak_f_avg {_fmt(s['peak_f_avg']['mean'])} pN/nm\n"
            )
    else:
        raise RunDirError(f"{info_path}: unknown run kind {kind!r}")
    for p in pngs:
        stream.write(f"wrote {p}\n")
    return pngs


def _report_fit(run_dir, info, stream) -> list[pathlib.Path]:
    """A fit directory: its report again (the overlay needs the fit itself: `sbhl fit` draws it)."""
    md = run_dir / "report.md"
    if not md.exists():
        raise RunDirError(f"{run_dir}: a fit directory without report.md")
    if info.get("status") == "not_converged":
        stream.write("the fit did not converge: its uncertainties are unavailable\n")
    stream.write(md.read_text())
    return sorted(run_dir.glob("*.png"))


def _fmt(x):
    return "nan" if x is None else f"{x:.4g}"
