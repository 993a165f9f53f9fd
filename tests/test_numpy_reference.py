"""Agreement with the independent NumPy/SciPy implementation in benchmarks/."""

import pathlib
import sys

import jax
import numpy as np
import pytest

import sbhl_jax as sb
from sbhl_jax.study import metrics

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
from numpy_reference import run_reference  # noqa: E402


@pytest.mark.slow
def test_same_population_same_crack_history():
    cfg = sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=8, length=160.0),
        population=sb.PopulationParams(density=1.0, n_bonds=3),
        loading=sb.LoadingParams(duration=0.25),
        # the reference computes in float64 and has no event-row budget
        solver=sb.SolverParams(dt_max=5e-4, precision="float64"),
    )
    key = jax.random.PRNGKey(3)
    ref = run_reference(cfg, key)
    res = sb.simulate(cfg, key)
    k = int(res.n_outputs)
    assert ref["result"] == "successful" and len(ref["time"]) == k
    t_j, c_j = metrics.crack_jumps(np.asarray(res.time[:k]), np.asarray(res.crack_length[:k]))
    t_r, c_r = metrics.crack_jumps(ref["time"], ref["crack_length"])
    np.testing.assert_array_equal(c_j, c_r)
    np.testing.assert_allclose(t_j, t_r, rtol=1e-6)
    scale = ref["interface_force"].max()
    np.testing.assert_allclose(
        np.asarray(res.interface_force[:k]), ref["interface_force"], atol=1e-9 * scale
    )
