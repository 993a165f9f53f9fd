"""The cohesive law for finite-element codes: traction-slip and the bilinear fit."""

import types

import numpy as np
import pytest

from sbhl_jax.cli import main
from sbhl_jax.study import cohesive


def test_bilinear_fit_recovers_a_known_law():
    slip = np.linspace(0.0, 200.0, 401)
    law = cohesive.bilinear(slip, 1500.0, 60.0, 180.0)
    fit = cohesive.fit_bilinear(slip, law)
    assert fit["peak_traction"] == pytest.approx(1500.0, rel=1e-3)
    assert fit["slip_at_peak"] == pytest.approx(60.0, rel=1e-3)
    assert fit["slip_at_failure"] == pytest.approx(180.0, rel=1e-3)
    assert fit["fracture_energy"] == pytest.approx(0.5 * 1500.0 * 180.0, rel=2e-3)
    # the curve's own area is the law's fracture energy (trapezoids of a piecewise-linear law)
    assert fit["curve_energy"] == pytest.approx(fit["fracture_energy"], rel=2e-3)
    assert fit["rms_residual"] < 1e-2 * 1500.0
    # with noise the parameters stay within a few percent, and the residual says how noisy
    rng = np.random.default_rng(0)
    noisy = law + 30.0 * rng.standard_normal(slip.size)
    fit = cohesive.fit_bilinear(slip, noisy)
    assert fit["peak_traction"] == pytest.approx(1500.0, rel=0.03)
    assert fit["slip_at_failure"] == pytest.approx(180.0, rel=0.03)
    assert fit["rms_residual"] == pytest.approx(30.0, rel=0.15)
    with pytest.raises(ValueError, match="positive traction"):
        cohesive.fit_bilinear(slip, np.zeros_like(slip))


def test_traction_slip_spreads_seeds_on_one_grid():
    def run(scale, top):
        u = np.linspace(0.0, top, 50)
        return types.SimpleNamespace(
            edge_displacement=u, f_avg=scale * cohesive.bilinear(u, 1.0, 50.0, top), n_outputs=50
        )

    stats = cohesive.traction_slip([run(1.0, 150.0), run(3.0, 200.0)], n_points=101)
    assert stats["slip"][-1] == 200.0 and stats["n_seeds"] == 2
    i = np.searchsorted(stats["slip"], 20.0)  # on the rising branch, where both are linear
    assert stats["min"][i] == pytest.approx(0.4) and stats["max"][i] == pytest.approx(1.2)
    assert stats["mean"][i] == pytest.approx(0.8) and stats["std"][i] == pytest.approx(0.8 / 2**0.5)
    # past a seed's last slip it has detached: traction 0
    assert stats["min"][-1] == 0.0


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--densities", "0"], "--densities must be finite and > 0"),
        (["--densities", "nan"], "--densities must be finite and > 0"),
        (["--mineralization", "1.5"], "--mineralization must lie in"),
        (["--n-blocks", "1"], "--n-blocks must be >= 2"),
        (["--seeds", "0"], "--seeds must be >= 1"),
        (["--workers", "0"], "--workers must be a positive integer"),
    ],
)
def test_cohesive_bad_options_are_refused_before_any_work(tmp_path, capsys, argv, message):
    out = tmp_path / "cohesive"
    assert main(["cohesive", "--out", str(out), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "cache").exists()
