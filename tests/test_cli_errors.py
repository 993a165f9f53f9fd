"""Bad input, failed runs and feedback of the `sbhl` command line.

Bad input is refused before any work: `cli.main` returns 2 (it is what the console
script passes to `sys.exit`, so a returned status means no traceback escaped), with
one `sbhl CMD: error: ...` line, and nothing is left on disk. Run-time failures go
through a subprocess of the real entry point: exit 1, no traceback, run.json "failed"
with the reason, and `sbhl report` saying what failed.
"""

import json
import os
import pathlib
import re
import subprocess
import sys

import numpy as np
import pytest

import sbhl_jax.cli as cli

ROOT = pathlib.Path(__file__).resolve().parents[1]


def one_error_line(err: str, command: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"sbhl {command}: error: "), err
    return lines[0]


def run_entry_point(argv, env, cwd):
    """`python -m sbhl_jax.cli ...`: the module the `sbhl` script runs, in a fresh process."""
    return subprocess.run(
        [sys.executable, "-m", "sbhl_jax.cli", *argv],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )


# ---------------------------------------------------------------- simulate, pull, sweep, report


@pytest.mark.parametrize(
    "argv, message",
    [
        (["simulate", "--kappa", "nan"], "--kappa must be finite and > 0, got nan"),
        (["simulate", "--kappa", "inf"], "--kappa must be finite and > 0, got inf"),
        (["simulate", "--kappa", "-1"], "--kappa must be finite and > 0, got -1.0"),
        (["simulate", "--window", "0"], "--window must be >= 1 (jumps), got 0"),
        (["simulate", "--window", "-3"], "--window must be >= 1 (jumps), got -3"),
        (["simulate", "--first-seed", "-1"], "--first-seed must be >= 0, got -1"),
        (["simulate", "--resume", "--overwrite"], "--resume continues the run in --out"),
        (["simulate", "--set", "solver.max_steps=100"], "solver.max_steps = 100 has no effect"),
        (["simulate", "--set", "output_rows=0"], "ChainConfig.output_rows must be >= 2, got 0"),
        (["simulate", "--set", "output_rows=-1"], "ChainConfig.output_rows must be >= 2, got -1"),
        (
            ["pull", "--set", "pull.waypoints=[100, nan]"],
            "PullParams.waypoints[1] must be finite and >= 0 nm, got nan",
        ),
        (
            ["pull", "--set", "pull.waypoints=[100, -40]"],
            "PullParams.waypoints[1] must be finite and >= 0 nm, got -40.0",
        ),
        (["pull", "--first-seed", "-1"], "--first-seed must be >= 0"),
        (
            ["sweep", "--param", "population.density=2,3", "--kappa", "nan"],
            "--kappa must be finite and > 0",
        ),
        (
            ["sweep", "--param", "solver.max_steps=100,200"],
            "solver.max_steps: has no effect on a chain run",
        ),
        (
            ["sweep", "--param", "population.density=2,3", "--set", "solver.max_steps=7"],
            "solver.max_steps = 7 has no effect",
        ),
    ],
)
def test_bad_options_refused_before_any_work(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    assert cli.main([*argv, "--preset", "smoke", "--out", str(out), "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err, argv[0])
    assert message in line
    assert "np.float64" not in line
    assert not out.exists()


def test_report_options_and_missing_folder(tmp_path, capsys):
    assert cli.main(["report", str(tmp_path), "--window", "0"]) == 2
    assert "--window must be >= 1" in one_error_line(capsys.readouterr().err, "report")
    assert cli.main(["report", str(tmp_path / "none")]) == 2
    assert "is not a run directory" in one_error_line(capsys.readouterr().err, "report")


@pytest.fixture(scope="module")
def env(subprocess_env):
    return subprocess_env


@pytest.mark.slow
def test_failed_simulate_marks_run_json_and_report_says_why(tmp_path, env, capsys):
    out = tmp_path / "sim"
    argv = ["simulate", "--preset", "smoke", "--set", "solver.max_trials=300", "--out", str(out)]
    p = run_entry_point(argv, env, tmp_path)
    assert p.returncode == 1
    assert "Traceback" not in p.stderr
    assert "compiling" in p.stderr  # said before the silent seconds of compilation
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("sbhl simulate: error: the run failed: RuntimeError: ")
    assert "max_trials" in last and "--overwrite" in last and "--resume" not in last
    # the budget that would reach the loading's end, scaled by the time covered
    assert re.search(
        r"300 trial steps reached t = \S+ s of 0\.\d+ s: raise SolverParams\.max_trials to about [\d,]+",
        last,
    ), last
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "failed" and "max_trials" in info["error"]
    assert not (out / "results.npz").exists()
    # the report says what failed (exit 1: the run failed), and --resume is refused
    assert cli.main(["report", str(out)]) == 1
    line = one_error_line(capsys.readouterr().err, "report")
    assert "the simulate run failed: RuntimeError" in line and "max_trials" in line
    assert cli.main([*argv, "--resume", "--quiet"]) == 2
    assert cli.main([*argv, "--quiet"]) == 2  # without: says it failed, and --overwrite
    assert "already holds a failed run (RuntimeError" in capsys.readouterr().err


@pytest.mark.slow
def test_failed_pull_marks_run_json(tmp_path, env, capsys):
    out = tmp_path / "pull"
    argv = ["pull", "--preset", "smoke", "--set", "solver.max_steps=5", "--out", str(out)]
    p = run_entry_point([*argv, "--quiet"], env, tmp_path)
    assert p.returncode == 1
    line = one_error_line(p.stderr, "pull")
    assert "the run failed: RuntimeError" in line and "max_steps" in line
    assert "--resume" not in line  # pull has none
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "failed" and "output buffer full" in info["error"]
    assert cli.main(["report", str(out)]) == 1
    assert "the pull run failed" in one_error_line(capsys.readouterr().err, "report")
    assert cli.main([*argv, "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err, "pull")
    assert "already holds a failed run" in line and "--resume" not in line


def test_pull_shows_a_bar(tmp_path, capsys):
    out = tmp_path / "pull"
    assert cli.main(["pull", "--preset", "smoke", "--seeds", "2", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "seed 0 (1/2): compiling and pulling" in err and "seed 1 (2/2)" in err
    assert "[" + "#" * 30 + "] 2 seed(s) pulled" in err
    assert json.loads((out / "run.json").read_text())["status"] == "complete"


def test_failed_sweep_marks_run_json(tmp_path, capsys, monkeypatch):
    """A value whose ensemble fails: run.json says "failed", with the reason (the failure
    itself is the simulate test's; here the ensemble raises it, without compiling one)."""
    module = sys.modules["sbhl_jax.runs.ensemble"]

    def fails(cfg, keys, **kw):
        raise RuntimeError("run 0: too many trial steps: raise SolverParams.max_trials")

    monkeypatch.setattr(module, "simulate_ensemble", fails)
    out = tmp_path / "sweep"
    argv = ["sweep", "--preset", "smoke", "--param", "population.density=2.5,3", "--quiet"]
    assert cli.main([*argv, "--out", str(out)]) == 1
    line = one_error_line(capsys.readouterr().err, "sweep")
    assert "the run failed: RuntimeError: run 0: too many trial steps" in line
    assert "values/" in line and "--overwrite" in line
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "failed" and "max_trials" in info["error"]
    assert not list((out / "values").iterdir())


# ---------------------------------------------------------------- --out refused before any work


def _out_argv(command, tmp_path):
    """A call of `command` that would run (tiny sizes) but for its --out."""
    if command == "fit":
        return ["fit", str(_flat_csv(tmp_path / "c.csv")), "--quiet", "--out"]
    if command == "sweep":
        return ["sweep", "--preset", "smoke", "--param", "population.density=2,3", "--out"]
    return [command, "--preset", "smoke", "--quiet", "--out"]


@pytest.fixture
def no_work(monkeypatch):
    """Building a config or loading a curve (the first work of a run) fails the test."""
    from sbhl_jax.runs import runfile

    def work(*a, **k):
        raise AssertionError("work started before --out was checked")

    monkeypatch.setattr(runfile, "build", work)
    monkeypatch.setattr(cli.fit, "_load_curves", work)


def _refused(capsys, command, argv, message):
    assert cli.main(argv) == 2
    line = one_error_line(capsys.readouterr().err, command)
    assert line == f"sbhl {command}: error: {message}"


OUT_COMMANDS = ["simulate", "pull", "sweep", "fit"]


@pytest.mark.parametrize("command", OUT_COMMANDS)
def test_out_that_is_a_file_is_refused(tmp_path, capsys, no_work, command):
    argv = _out_argv(command, tmp_path)
    target = tmp_path / "runs"
    target.write_text("keep")
    _refused(
        capsys,
        command,
        [*argv, str(target)],
        f"--out {target}: exists and is a file; give a folder path",
    )
    below = target / "x"
    _refused(
        capsys, command, [*argv, str(below)],
        f"--out {below}: {target} is a file, not a folder; give a folder path",
    )  # fmt: skip
    assert target.read_text() == "keep"
    _refused(
        capsys,
        command,
        [*argv, str(target), "--overwrite"],
        f"--out {target}: exists and is a file; give a folder path",
    )


@pytest.mark.parametrize("command", OUT_COMMANDS)
def test_out_that_is_not_empty_needs_overwrite(tmp_path, capsys, no_work, command):
    out = tmp_path / "runs"
    out.mkdir()
    (out / "notes.txt").write_text("keep")
    _refused(
        capsys, command, [*_out_argv(command, tmp_path), str(out)],
        f"{out} is not empty (it holds notes.txt); pass --overwrite to replace what a run "
        "wrote there, or choose another --out",
    )  # fmt: skip
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "keep"


@pytest.mark.skipif(
    not pathlib.Path("/proc/self").is_dir() or os.access("/proc/self", os.W_OK),
    reason="needs Linux's /proc/self, a folder where nobody (root included) creates anything",
)
@pytest.mark.parametrize("command", OUT_COMMANDS)
def test_out_that_cannot_be_written_is_refused(tmp_path, capsys, no_work, command):
    out = pathlib.Path("/proc/self/sbhl-run")
    _refused(
        capsys, command, [*_out_argv(command, tmp_path), str(out)],
        f"--out {out}: /proc/self, where it would be created, is not writable; give a folder "
        "you can write to",
    )  # fmt: skip
    assert not out.exists()


@pytest.mark.skipif(
    hasattr(os, "geteuid") and os.geteuid() == 0,
    reason="root writes into a folder whatever its mode (the /proc/self test runs for root)",
)
@pytest.mark.parametrize("command", OUT_COMMANDS)
def test_out_in_a_read_only_folder_is_refused(tmp_path, capsys, no_work, command):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        argv = _out_argv(command, tmp_path)
        _refused(
            capsys, command, [*argv, str(ro / "run")],
            f"--out {ro / 'run'}: {ro}, where it would be created, is not writable; give a "
            "folder you can write to",
        )  # fmt: skip
        _refused(
            capsys, command, [*argv, str(ro)],
            f"--out {ro}: the folder is not writable; give a folder you can write to",
        )  # fmt: skip
        assert not list(ro.iterdir())
    finally:
        ro.chmod(0o700)


def test_cohesive_and_figure_refuse_a_file_as_out(tmp_path, capsys, monkeypatch):
    from sbhl_jax.runs import runcache

    def work(*a, **k):
        raise AssertionError("work started before --out was checked")

    monkeypatch.setattr(runcache, "ensure_runs", work)
    monkeypatch.setenv("SBHL_EXPERIMENTS", str(tmp_path / "nowhere"))
    target = tmp_path / "results"
    target.write_text("keep")
    message = f"--out {target}: exists and is a file; give a folder path"
    _refused(capsys, "cohesive", ["cohesive", "--out", str(target)], message)
    _refused(capsys, "figure", ["figure", "4", "--out", str(target)], message)
    assert target.read_text() == "keep"


# ---------------------------------------------------------------- fit


def _jpk_text(path, force_value="{f:.17g}"):
    """A tiny JPK text export (retract only) whose force column is `force_value`."""
    x = np.linspace(0.0, 100e-9, 50)
    rows = "\n".join(f"{v:.17g} {force_value.format(f=-1e-11)}" for v in x)
    path.write_text(
        "# TEXT EXPORT\n# segmentIndex: 0\n# segment: retract\n"
        "# columns: tipSampleSeparation vDeflection\n# units: m N\n" + rows + "\n"
    )
    return path


def _flat_csv(path):
    x = np.linspace(-5.0, 200.0, 400)
    f = np.where(x < 0, 300.0 * x, 0.0) + np.random.default_rng(0).normal(0, 3.0, x.size)
    path.write_text(
        "extension_nm,force_pN\n" + "\n".join(f"{a},{b}" for a, b in zip(x, f, strict=True))
    )
    return path


FIT_FILES = {
    "empty.txt": (lambda p: p.write_text(""), "empty file"),
    "blank.txt": (lambda p: p.write_text("\n   \n\n"), "no data rows"),
    "binary.txt": (
        lambda p: p.write_bytes(bytes(range(256)) * 4),
        "binary.txt: a binary file, not a text export",
    ),
    "token.txt": (lambda p: p.write_text("1e-10 2e-9\n3e-10 abc\n"), ":2: not a number: 'abc'"),
    "columns.csv": (lambda p: p.write_text("x,force\n1,2\n"), "lacks ['extension_nm', 'force_pN']"),
    "header.csv": (lambda p: p.write_text("extension_nm,force_pN\n"), "no data rows"),
    "nan.txt": (lambda p: _jpk_text(p, "nan"), "NaN in every one of its 50 rows"),
    "flat.csv": (_flat_csv, "none of the 1 curves has peaks"),
    "units.txt": (
        lambda p: p.write_text("469.4 -0.04\n469.3 -0.03\n0.1 2.1\n"),
        "the units are probably wrong",
    ),
}


@pytest.mark.parametrize("name", sorted(FIT_FILES))
def test_fit_bad_file_is_one_line_exit_2(tmp_path, capsys, name):
    make, message = FIT_FILES[name]
    path = tmp_path / name
    make(path)
    out = tmp_path / "fit"
    assert cli.main(["fit", str(path), "--out", str(out), "--quiet"]) == 2
    line = one_error_line(capsys.readouterr().err, "fit")
    assert message in line
    assert not out.exists()


@pytest.mark.parametrize(
    "option, message",
    [
        (["--speed", "0"], "--speed must be finite and > 0 nm/s, got 0.0"),
        (["--speed", "-500"], "--speed must be finite and > 0 nm/s, got -500.0"),
        (["--speed", "nan"], "--speed must be finite and > 0 nm/s, got nan"),
        (["--speed", "100,fast"], "--speed must be a number or one per FILE, comma-separated"),
        (["--speed", "100,1000"], "--speed gives 2 speeds for 1 FILEs: give one, or one per FILE"),
        (["--speed", "100,-1"], "--speed must be finite and > 0 nm/s, got -1.0"),
        (["--max-iter", "-1"], "--max-iter must be >= 0"),
        (["--max-curves", "0"], "--max-curves must be >= 1"),
        # the uncertainty options, refused the same way (one line, exit 2, nothing on disk)
        (["--n-bootstrap", "0"], "--n-bootstrap must be >= 2, got 0"),
        (["--n-bootstrap", "1"], "--n-bootstrap must be >= 2, got 1"),
        (["--cv-folds", "1"], "--cv-folds must be 0 (off) or >= 2, got 1"),
        (["--cv-folds", "-3"], "--cv-folds must be 0 (off) or >= 2, got -3"),
        (
            ["--variant", "mixed"],
            "--variant must be one of shared, offset, hierarchical, hierarchical+offset, "
            "got 'mixed'",
        ),
        (["--uncertainty", "jackknife"], "--uncertainty must be one of sandwich, hessian, "),
        (["--points", "peaks"], "--points must be one of curve, branches, got 'peaks'"),
        (["--seed", "-1"], "--seed must be >= 0, got -1"),
        (["--kinetics", "kramers"], "--kinetics must be one of bell, dhs, got 'kramers'"),
        (
            ["--end-bond", "first"],
            "--end-bond must be one of after_loops, whole_curve, got 'first'",
        ),
        (["--nu", "0.5"], "--nu is the DHS barrier's shape: give it with --kinetics dhs"),
        (["--kinetics", "dhs", "--nu", "1"], "--nu must lie in (0, 1) (1 is Bell's law"),
        (["--kinetics", "dhs", "--nu", "nan"], "--nu must lie in (0, 1)"),
        (
            ["--heterogeneity", "dx_break"],
            "--heterogeneity names alpha0, alpha_end, comma-separated; got 'dx_break'",
        ),
        (["--heterogeneity", "alpha0,alpha0"], "--heterogeneity names a parameter twice"),
    ],
)
def test_fit_bad_options(tmp_path, capsys, option, message):
    path = _flat_csv(tmp_path / "c.csv")
    out = tmp_path / "fit"
    assert cli.main(["fit", str(path), *option, "--out", str(out)]) == 2
    assert message in one_error_line(capsys.readouterr().err, "fit")
    assert not out.exists()


def test_fit_choices_are_the_library_ones():
    """The choices of `sbhl fit` are the library's own."""
    from sbhl_jax.afm import fit as afm_fit

    assert cli.fit.FIT_VARIANTS == tuple(afm_fit.VARIANTS)
    assert cli.fit.FIT_UNCERTAINTY == afm_fit.UNCERTAINTY_METHODS


def test_fit_empty_folder_and_folder_of_unreadable_files(tmp_path, capsys):
    folder = tmp_path / "curves"
    folder.mkdir()
    assert cli.main(["fit", str(folder), "--out", str(tmp_path / "fit")]) == 2
    assert "folder holds no curve files" in one_error_line(capsys.readouterr().err, "fit")
    (folder / "empty.txt").write_text("")
    assert cli.main(["fit", str(folder), "--out", str(tmp_path / "fit")]) == 2
    err = capsys.readouterr().err
    assert "warning: skipped unreadable file" in err
    assert "no readable curves" in err.strip().splitlines()[-1]
    assert not (tmp_path / "fit").exists()


def test_fit_refuses_an_existing_folder(tmp_path, capsys):
    out = tmp_path / "sim"
    out.mkdir()
    (out / "run.json").write_text('{"kind": "simulate", "status": "complete"}')
    (out / "results.npz").write_bytes(b"keep")
    path = _flat_csv(tmp_path / "c.csv")
    assert cli.main(["fit", str(path), "--out", str(out)]) == 2
    line = one_error_line(capsys.readouterr().err, "fit")
    assert "is not empty" in line and "--overwrite" in line
    assert (out / "results.npz").read_bytes() == b"keep"  # untouched
    # --overwrite replaces them only once a fit has succeeded: bad input leaves them
    (tmp_path / "bad.csv").write_text("extension_nm,force_pN\n")
    assert cli.main(["fit", str(tmp_path / "bad.csv"), "--out", str(out), "--overwrite"]) == 2
    assert "no data rows" in one_error_line(capsys.readouterr().err, "fit")
    assert (out / "results.npz").read_bytes() == b"keep"


@pytest.mark.slow
def test_unconverged_fit_of_a_folder(tmp_path, capsys, afm_dir, monkeypatch):
    """--max-iter 0: a warning, uncertainties unavailable, exit 3; the folder's unreadable
    files are skipped with a warning each and counted in the report, and a measurement
    saved in two formats is fitted once (--strict refuses both)."""
    from sbhl_jax.afm import report as afm_report

    figures = []
    draw = afm_report.plot_overlay
    monkeypatch.setattr(afm_report, "plot_overlay", lambda *a, **k: figures.append(draw(*a, **k)))
    folder = tmp_path / "curves"
    folder.mkdir()
    for name in ("0441", "0446"):  # temporary copies of the shared data, never in the repo
        src = afm_dir / "fodis" / f"jpk-force-save-{name}.txt"
        (folder / f"a{name}.txt").write_bytes(src.read_bytes())
    native = afm_dir / "fodis" / "jpk-force" / "force-save-0446.jpk-force"
    (folder / "d0446.jpk-force").write_bytes(native.read_bytes())  # a0446.txt's measurement
    (folder / "b_empty.txt").write_text("")
    _jpk_text(folder / "c_nan.txt", "nan")
    out = tmp_path / "fit"
    rc = cli.main(["fit", str(folder), "--max-iter", "0", "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 3 == cli.EXIT.not_converged
    err = captured.err
    assert "Traceback" not in err
    assert err.count("warning: skipped unreadable file") == 2
    assert "d0446.jpk-force) is the measurement of 'a0446'" in err and "kept once" in err
    for stage in ("preprocessing 2 curves", "stage 1", "stage 2", "report: residuals"):
        assert stage in err
    assert "loss" in err and "|scaled gradient|" in err
    assert f"sbhl fit -> {out}" in err  # the output folder, named at the end
    assert err.strip().splitlines()[-1].startswith("sbhl fit: warning: the fit did not converge")
    report = json.loads((out / "report.json").read_text())
    assert report["converged"] is False and report["uncertainty_available"] is False
    assert all(row["plus_minus"] is None for row in report["table"])
    assert report["n_unreadable"] == 2
    assert [pathlib.Path(u["file"]).name for u in report["unreadable_files"]] == [
        "b_empty.txt",
        "c_nan.txt",
    ]
    assert "not converged" in captured.out and "| n/a |" in captured.out
    assert "2 unreadable file(s) skipped" in (out / "report.md").read_text()
    assert report["n_duplicate_measurements"] == 1
    assert "1 measurement(s) read twice, fitted once" in (out / "report.md").read_text()
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "not_converged" and info["kind"] == "fit"
    assert (out / "overlay.png").stat().st_size > 0
    (fig,) = figures  # force labelled on every curve panel, the histogram's density too
    *curve_axes, hist = fig.axes
    assert len(curve_axes) == 2 and all(ax.get_ylabel() == "force (pN)" for ax in curve_axes)
    assert hist.get_ylabel() == "probability density (1/pN)"
    # `sbhl report` of a fit folder prints its report again
    assert cli.main(["report", str(out)]) == 0
    assert "did not converge" in capsys.readouterr().out
    # --strict: the first unreadable file fails the fit, before any work
    assert cli.main(["fit", str(folder), "--strict", "--out", str(tmp_path / "strict")]) == 2
    line = one_error_line(capsys.readouterr().err, "fit")
    assert "b_empty.txt: empty file (--strict" in line
    assert not (tmp_path / "strict").exists()
    for f in ("b_empty.txt", "c_nan.txt"):
        (folder / f).unlink()
    assert cli.main(["fit", str(folder), "--strict", "--out", str(tmp_path / "strict")]) == 2
    line = one_error_line(capsys.readouterr().err, "fit")
    assert "read twice (--strict: each measurement once)" in line
    assert not (tmp_path / "strict").exists()
    # the existing output folder needs --overwrite
    assert cli.main(["fit", str(folder), "--out", str(out), "--quiet"]) == 2
    assert "--overwrite" in one_error_line(capsys.readouterr().err, "fit")


# ---------------------------------------------------------------- figures


def _capture_figures(monkeypatch):
    from sbhl_jax.study import plotting

    figs = []
    monkeypatch.setattr(plotting, "save", lambda fig, path: figs.append(fig) or path)
    return figs


def test_sweep_figure_units_and_points_from_fewer_seeds(monkeypatch):
    from sbhl_jax.study import rundir

    figs = _capture_figures(monkeypatch)
    row = {k: 1.0 for k in rundir.SCALARS}
    short = {**row, "stable_speed": None}  # a metric undefined for one seed
    rundir.draw_sweep(".", "population.density", [5.0, 10.0], [[row, row], [row, short]])
    (fig,) = figs
    ax_speed = fig.axes[0]
    assert ax_speed.get_xlabel() == "population.density (polymers/nm)"
    assert [t.get_text() for t in ax_speed.texts] == ["n = 1"]  # the hollow point says its n
    assert not fig.axes[1].texts  # critical_length has both seeds everywhere
    assert "hollow: over fewer" in fig._suptitle.get_text()
    assert rundir.param_label("dynamic.beta") == "dynamic.beta (run-file units: nm, pN, s)"


# ---------------------------------------------------------------- the README's claims


def test_run_stopped_inside_the_library(tmp_path, capsys, monkeypatch):
    """Whatever stops a run (an IndexError from inside JAX, Ctrl-C) leaves a truthful run.json."""
    module = sys.modules["sbhl_jax.runs.simulate"]

    def index_error(*a, **k):
        raise IndexError("index 7 is out of bounds for axis 0 with size 2")

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    argv = ["simulate", "--preset", "smoke", "--quiet", "--out"]
    monkeypatch.setattr(module, "simulate", index_error)
    assert cli.main([*argv, str(tmp_path / "a")]) == 1
    line = one_error_line(capsys.readouterr().err, "simulate")
    assert "the run failed: IndexError: index 7 is out of bounds" in line
    info = json.loads((tmp_path / "a" / "run.json").read_text())
    assert info["status"] == "failed" and info["error"].startswith("IndexError: index 7")

    monkeypatch.setattr(module, "simulate", interrupt)
    assert cli.main([*argv, str(tmp_path / "b")]) == 130
    line = one_error_line(capsys.readouterr().err, "simulate")
    assert "interrupted" in line and "--resume" in line
    assert json.loads((tmp_path / "b" / "run.json").read_text())["status"] == "interrupted"
    assert cli.main(["report", str(tmp_path / "b")]) == 2
    line = one_error_line(capsys.readouterr().err, "report")
    assert "the simulate run is 'interrupted', not complete: continue it" in line


def test_report_of_a_running_pull_says_run_it_again(tmp_path, capsys):
    (tmp_path / "run.json").write_text('{"kind": "pull", "status": "running", "seeds": [0]}')
    assert cli.main(["report", str(tmp_path)]) == 2
    line = one_error_line(capsys.readouterr().err, "report")
    assert "the pull run is 'running', not complete: run it again with --overwrite" in line


def test_fit_speed_per_file_reaches_the_curves_that_do_not_say_theirs(tmp_path):
    """`--speed 100,10000` gives each FILE its own speed (a folder's curves take its value);
    a curve whose file states its speed keeps it."""
    from sbhl_jax.afm import AFMCurve
    from sbhl_jax.afm.io import save_csv
    from sbhl_jax.cli import fit as cli_fit

    x = np.linspace(0.0, 100.0, 50)

    def curve(name, speed=None):  # three measurements, not one read thrice
        return AFMCurve(extension=x, force=np.sin(x) + ord(name[-1]), name=name, speed=speed)

    slow = save_csv(curve("slow"), tmp_path / "slow.csv")
    folder = tmp_path / "fast"
    folder.mkdir()
    save_csv(curve("fast-a"), folder / "a.csv")
    save_csv(curve("fast-b", speed=3000.0), folder / "b.csv")  # its file says 3000
    args = cli.parser().parse_args(["fit", str(slow), str(folder), "--speed", "100,10000"])
    cli_fit.check_args(args)
    curves, _, _ = cli_fit._load_curves(args)
    assert {c.name: c.speed for c in curves} == {"slow": 100.0, "fast-a": 1e4, "fast-b": 3000.0}
    one = cli.parser().parse_args(["fit", str(slow), str(folder), "--speed", "250"])
    cli_fit.check_args(one)
    assert one.speeds == [250.0, 250.0]
