"""The `sbhl` command line, run files, run directories and checkpoint/resume.

Chain runs go through subprocesses that share one JAX compilation cache, so the
smoke chain is compiled once for the uninterrupted, the killed and the resumed run.
"""

import json
import pathlib
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import sbhl_jax as sb
import sbhl_jax.cli as cli
from sbhl_jax.cli import lifecycle
from sbhl_jax.runs import runfile
from sbhl_jax.study import rundir

ROOT = pathlib.Path(__file__).resolve().parents[1]
CHUNK = "500"  # the smoke run takes ~12 000 trial steps: ~24 checkpoints


def run_cli(argv, env, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "sbhl_jax.cli", *argv],
        env=env,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


@pytest.fixture(scope="module")
def env(subprocess_env):
    return subprocess_env


@pytest.fixture(scope="module")
def reference(tmp_path_factory, env):
    """An uninterrupted `sbhl simulate --preset smoke` run directory."""
    out = tmp_path_factory.mktemp("runs") / "reference"
    p = run_cli(["simulate", "--preset", "smoke", "--chunk-size", CHUNK, "--out", str(out)], env)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    (out.parent / "reference.stderr").write_text(err)  # what the user saw (test_progress_...)
    return out


def read_npz(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_run_files_rebuild_every_preset_exactly(tmp_path):
    for kind in ("simulate", "pull"):
        for name in ("paper", "smoke"):
            cfg = runfile.preset(kind, name)
            cfg = cfg.resolved() if kind == "simulate" else cfg
            f = tmp_path / f"{kind}_{name}.toml"
            f.write_text(runfile.to_toml(cfg))
            # from the other preset, so every field must come from the file
            other = "smoke" if name == "paper" else "paper"
            back = runfile.build(kind, other, files=[f])
            back = back.resolved() if kind == "simulate" else back
            assert jax.tree.structure(back) == jax.tree.structure(cfg)
            assert all(
                np.array_equal(a, b)
                for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(cfg), strict=True)
            )
            assert runfile.to_toml(back) == runfile.to_toml(cfg)


def test_overrides_map_onto_the_parameter_objects(tmp_path):
    f = tmp_path / "run.toml"
    f.write_text('thresholds = "stochastic"\n[population]\ndensity = 10\n[fibril]\nn_blocks = 20\n')
    cfg = runfile.build(
        "simulate", "paper", [f], ["population.density=12.5", "dynamic.mode=quasistatic"]
    )
    assert cfg.population.density == 12.5 and isinstance(cfg.population.density, float)
    assert cfg.fibril.n_blocks == 20 and cfg.thresholds == "stochastic"
    assert cfg.dynamic.mode == "quasistatic"
    # a solved mineralized failure strain is re-solved when what it depends on changes
    ratio4 = runfile.build("simulate", "paper", sets=["fibril.dissipation_ratio=4"])
    assert (
        ratio4.fibril.failure_strain_mineralized
        == sb.FibrilParams(dissipation_ratio=4.0).failure_strain_mineralized
    )
    assert ratio4.fibril.failure_strain_mineralized < sb.FibrilParams().failure_strain_mineralized


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--preset", "huge"], "unknown preset 'huge'; valid presets: paper, smoke"),
        (
            ["--set", "populaton.density=5"],
            "unknown section or key 'populaton'; valid: [fibril], [population]",
        ),
        (
            ["--set", "population.densty=5"],
            "unknown key 'densty' in [population]; valid keys: density, n_bonds",
        ),
        (["--set", "population.density=-5"], "PopulationParams.density must be finite and > 0"),
        (["--set", "population.n_bonds=2.5"], "population.n_bonds must be an integer, got 2.5"),
        (["--set", "thresholds=sometimes"], "ChainConfig.thresholds must be one of"),
        (["--seeds", "0"], "--seeds must be >= 1"),
    ],
)
def test_bad_input_is_refused_before_any_work(tmp_path, capsys, argv, message):
    out = tmp_path / "run"
    assert cli.main(["simulate", *argv, "--out", str(out), "--quiet"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_toml_error_names_file_and_line(tmp_path, capsys):
    f = tmp_path / "broken.toml"
    f.write_text("[population]\ndensity = 10\nn_bonds = = 4\n")
    assert cli.main(["simulate", "--config", str(f), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "line 3" in err
    f.write_text("[population]\ndensity = 10\n\n[solver]\ndt_maxx = 1e-3\n")
    assert cli.main(["simulate", "--config", str(f), "--out", str(tmp_path / "r")]) == 2
    assert f"{f}:5: unknown key 'dt_maxx' in [solver]" in capsys.readouterr().err


def test_sweep_checks_every_value_first(tmp_path, capsys):
    out = tmp_path / "sweep"
    argv = ["sweep", "--preset", "smoke", "--param", "population.density=5,-1", "--out", str(out)]
    assert cli.main(argv) == 2
    assert "PopulationParams.density must be finite and > 0" in capsys.readouterr().err
    assert not out.exists()


def test_help_shows_examples(capsys):
    for command in cli.EXAMPLES:
        with pytest.raises(SystemExit) as exc:
            cli.main([command, "--help"])
        assert exc.value.code == 0
        assert f"sbhl {command}" in capsys.readouterr().out


@pytest.mark.slow
def test_run_directory_holds_everything(reference):
    for name in ("config.toml", "run.json", "results.npz", "metrics.json", "simulation.png"):
        assert (reference / name).is_file(), name
    assert not (reference / "checkpoint").exists()  # removed once the run is complete
    info = json.loads((reference / "run.json").read_text())
    assert info["status"] == "complete" and info["seeds"] == [0]
    assert info["package_version"] == sb.__version__
    assert "commit" in info["git"] and info["timings"]["0"]["wall_s"] > 0
    # the config on disk is the one that ran: it rebuilds the same fingerprint
    cfg = runfile.build("simulate", "paper", files=[reference / "config.toml"]).resolved()
    assert cfg.fibril.n_blocks == 8 and cfg.population.density == 2.5
    toml = runfile.to_toml(cfg, "sbhl simulate: resolved config (preset smoke)")
    assert runfile.fingerprint(toml, [0], sb.__version__) == info["fingerprint"]
    # the results are a complete, balanced run of that config
    res = rundir.simulation_result(read_npz(reference / "results.npz"), *info["lengths"])
    k = int(res.n_outputs[0])
    assert int(res.n_attached[0, k - 1]) == 0
    work = res.energy["external_work"][0, k - 1]
    assert abs(res.energy["balance_error"][0, k - 1]) < 1e-2 * work


def test_progress_says_compiling_and_ends_at_100_percent(reference):
    """The run ends at full detachment, long before loading.duration: its bar reads 100 %."""
    err = (reference.parent / "reference.stderr").read_text()
    assert err.index("compiling") < err.index("t = ")  # said before the silent compilation
    bars = [b for b in err.replace("\r", "\n").splitlines() if b.startswith("[")]
    assert bars[-1].startswith("[" + "#" * 30 + "] 100 %")
    assert "100 %" not in bars[0]
    info = json.loads((reference / "run.json").read_text())
    assert info["status"] == "complete"


def test_simulation_figure_names_the_case_and_tells_seeds_apart(reference, monkeypatch):
    from sbhl_jax.study import plotting

    figs = []
    monkeypatch.setattr(plotting, "save", lambda fig, path: figs.append(fig) or path)
    info = json.loads((reference / "run.json").read_text())
    res = rundir.simulation_result(read_npz(reference / "results.npz"), *info["lengths"])
    two = jax.tree.map(lambda a: np.concatenate([a, a]), res)  # seed 1 = seed 0: overlapping
    rundir.draw_simulation(reference, two, [0, 1], rundir.case_title(reference, info))
    (fig,) = figs
    title = fig._suptitle.get_text()
    assert title.startswith("sbhl simulate (preset smoke): 8 blocks of 20 nm, D = 2.5/nm, N = 2")
    crack, force, _ = fig.axes
    for ax in (crack, force):
        a, b = ax.get_lines()[:2]
        assert a.get_linestyle() != b.get_linestyle()  # the second seed is not hidden
        assert a.get_alpha() < 1


def test_report_redraws_without_rerunning(reference, tmp_path, monkeypatch, capsys):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(reference, run)
    before = json.loads((run / "metrics.json").read_text())
    (run / "simulation.png").unlink()
    (run / "metrics.json").unlink()

    def no_run(*a, **k):
        raise AssertionError("sbhl report must not simulate")

    monkeypatch.setattr(sys.modules["sbhl_jax.runs.simulate"], "simulate", no_run)
    monkeypatch.setattr(sys.modules["sbhl_jax.runs.ensemble"], "simulate_ensemble", no_run)
    assert cli.main(["report", str(run)]) == 0
    assert (run / "simulation.png").stat().st_size > 0
    assert json.loads((run / "metrics.json").read_text()) == before
    out = capsys.readouterr().out
    assert "initiation_time" in out
    for name in ("window_speed", "wake_ratio", "critical_length_wake", "stable_acceleration"):
        assert name in out  # how the crack grows (docs/model/crack_growth.md)
    assert np.isfinite(before["per_seed"]["0"]["critical_length_wake"])
    # one seed: a mean without a spread (no "± 0 (n = 1)")
    assert "(one seed)" in out and "±" not in out
    # the summary says how each seed's run ended
    assert "ended: interface detached: every polymer let go" in out
    assert before["per_seed"]["0"]["ending"] == "detached" and before["method"] == "breakpoint"
    # another κ recomputes the metrics from the stored results, still without a run
    assert cli.main(["report", str(run), "--kappa", "1.5"]) == 0
    assert json.loads((run / "metrics.json").read_text())["kappa"] == 1.5
    assert cli.main(["report", str(run), "--method", "runaway", "--window", "3"]) == 0
    assert json.loads((run / "metrics.json").read_text())["method"] == "runaway"


@pytest.mark.slow
def test_killed_run_resumes_to_identical_results(reference, tmp_path, env, capsys):
    out = tmp_path / "killed"
    argv = ["simulate", "--preset", "smoke", "--chunk-size", CHUNK, "--out", str(out), "--quiet"]
    p = run_cli(argv, env)
    state = out / "checkpoint" / "seed_0" / "quasistatic.eqx"
    deadline = time.monotonic() + 240
    while not state.exists() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.communicate()
    assert p.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert state.exists()  # killed after at least one chunk was saved
    assert not (out / "results.npz").exists()
    assert json.loads((out / "run.json").read_text())["status"] == "running"

    assert cli.main(argv) == 2  # without --resume: refused, nothing touched
    assert "pass --resume to continue it" in capsys.readouterr().err

    resumed = run_cli([*argv, "--resume"], env)
    _, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err
    info = json.loads((out / "run.json").read_text())
    assert info["timings"]["0"]["resumed"] is True
    a, b = read_npz(out / "results.npz"), read_npz(reference / "results.npz")
    assert sorted(a) == sorted(b)
    for k in a:
        assert np.array_equal(a[k], b[k], equal_nan=True), k


def test_resume_refuses_another_config_and_says_why(reference, capsys):
    argv = ["simulate", "--preset", "smoke", "--set", "population.density=6", "--seeds", "2"]
    assert cli.main([*argv, "--out", str(reference), "--resume", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "population.density: 2.5 -> 6.0" in err and "seeds: [0] -> [0, 1]" in err


@pytest.mark.slow
def test_pull_matches_the_library_call(tmp_path, env):
    out = tmp_path / "pull"
    p = run_cli(["pull", "--set", "pull.x_max=300", "--out", str(out), "--quiet"], env)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    arrays = read_npz(out / "results.npz")
    k_pop, _ = jax.random.split(jax.random.PRNGKey(0))
    pop = sb.sample_population(k_pop, 1, 4, sb.PopulationParams(n_bonds=4))
    direct = sb.pull(pop, sb.PolymerParams(), 1e3, 300.0)
    assert np.array_equal(arrays["force"][0], np.asarray(direct.force))
    m = json.loads((out / "metrics.json").read_text())["per_seed"]["0"]
    # x_max = 300 nm exceeds every contour length (<= 225 nm): the end bond must have gone
    assert m["n_end_ruptures"] == 1 and m["n_sacrificial_ruptures"] <= 4
    assert m["peak_force"] == pytest.approx(float(np.max(direct.force)))


def test_figure_forwards_out_and_quick(tmp_path, monkeypatch):
    exp = tmp_path / "experiments"
    exp.mkdir()
    log = tmp_path / "argv.json"
    fake = f"import json, sys; json.dump(sys.argv[1:], open({str(log)!r}, 'w'))\n"
    for script in {s for s, _, _ in cli.figure.FIGURES.values()}:
        (exp / script).write_text(fake)
    monkeypatch.setenv("SBHL_EXPERIMENTS", str(exp))
    assert cli.main(["figure", "9", "--quick", "--out", str(tmp_path / "res")]) == 0
    got = json.loads(log.read_text())
    assert got == [
        "--fig",
        "9",
        "--out",
        str(tmp_path / "res" / "fig9"),
        "--n-blocks",
        "20",
        "--seeds",
        "2",
    ]
    assert cli.main(["figure", "11", "--quick", "--out", str(tmp_path / "res")]) == 0
    assert json.loads(log.read_text())[-1] == "--reduced"


def test_figure_without_experiments_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SBHL_EXPERIMENTS", str(tmp_path / "nowhere"))
    assert cli.main(["figure", "4"]) == 2
    assert "experiments/ folder, not found" in capsys.readouterr().err


@pytest.mark.skipif(hasattr(sb, "fit_afm"), reason="fitting is merged: its own tests cover it")
def test_fit_says_what_it_needs(capsys):
    assert cli.main(["fit", "curve.csv"]) == 2
    assert "sbhl fit needs sbhl_jax.afm.fit_afm, not yet merged" in capsys.readouterr().err


def test_overwrite_removes_only_what_a_run_wrote(tmp_path):
    import argparse

    for name in ("run.json", "config.toml", "results.npz", "simulation.png", "notes.txt"):
        (tmp_path / name).write_text("x")
    (tmp_path / "checkpoint").mkdir()
    args = argparse.Namespace(resume=False, overwrite=False, out=str(tmp_path))
    with pytest.raises(cli.CLIError, match="already holds a run"):
        lifecycle.RunFolder.checked(args, "simulate")
    args.overwrite = True
    lifecycle.RunFolder.checked(args, "simulate").prepare("f", "", {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


AFM_DATA = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "afm" / "fodis"


_NO_AFM_DATA = pytest.mark.skipif(
    not (AFM_DATA / "CNGA1_104_selected.txt").exists(),
    reason="real AFM curves not found in ../shared/data/afm/fodis (kept outside the repository)",
)


def _fit_cli(tmp_path, *extra):
    out = tmp_path / "fit"
    argv = ["fit", str(AFM_DATA / "CNGA1_104_selected.txt"), "--max-curves", "8", "--out", str(out)]
    assert cli.main([*argv, "--quiet", *extra]) == 0
    return json.loads((out / "report.json").read_text()), out


@pytest.mark.slow
@_NO_AFM_DATA
def test_fit_flags_reach_variant_uncertainty_and_cross_validation(tmp_path, capsys):
    """`sbhl fit` on 8 CNGA1 curves with the uncertainty, cross-validation and heterogeneity
    flags and the default variant: the report names the variant (hierarchical+offset), the
    heterogeneous α0 with its spread, and the uncertainty method, carries the bootstrap and
    the cross-validated PIT, and the overlay is drawn; a 1-fold cross-validation is refused."""
    rep, out = _fit_cli(
        tmp_path, "--uncertainty", "bootstrap", "--n-bootstrap", "3", "--cv-folds", "3",
        "--heterogeneity", "alpha0",
    )  # fmt: skip
    assert rep["variant"] == "hierarchical+offset" and rep["uncertainty_method"] == "bootstrap"
    assert rep["heterogeneity"] == ["alpha0"] and rep["alpha0_spread_log"] > 0.0
    assert "alpha0_spread_std_log" in rep["bootstrap"]
    assert rep["bootstrap"]["n_resamples"] == 3
    assert (
        rep["cross_validation"]["folds"] == 3 and 0.0 <= rep["cross_validation"]["ks_pit"][1] <= 1.0
    )
    assert rep["persistence_length_spread_log"] > 0.0
    assert (out / "overlay.png").exists()
    assert "cross-validated PIT" in capsys.readouterr().out
    assert cli.main(["fit", str(AFM_DATA / "CNGA1_104_selected.txt"), "--cv-folds", "1"]) == 2


@pytest.mark.fit_scale
@_NO_AFM_DATA
def test_fit_compare_variants_writes_the_table(tmp_path):
    """`--compare-variants`: the four variants and the per-peak row, with AIC and BIC."""
    rep, _ = _fit_cli(tmp_path, "--compare-variants", "--cv-folds", "0")
    names = [r["variant"] for r in rep["variant_table"]]
    assert names[:4] == ["shared", "offset", "hierarchical", "hierarchical+offset"]
    assert all(r["aic"] is not None for r in rep["variant_table"][:4])
    assert rep["variant_table"][-1]["n_parameters"] > rep["variant_table"][3]["n_parameters"]
