import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sbhl_jax as sb


def test_defaults_are_the_papers():
    p = sb.PolymerParams()
    assert (p.alpha0, p.beta0, p.alpha_end) == (0.3, 0.003, 0.1)
    assert (p.dx_break, p.dx_form, p.dx_end, p.persistence_length) == (0.25, 0.1, 0.15, 0.1)
    assert p.kT == 4.114 and p.z_reg == 0.99
    assert sb.PolymerParams.at_temperature(298.0).kT == pytest.approx(4.114, rel=1e-3)
    q = sb.PopulationParams()
    assert (q.density, q.n_bonds, q.lc_min, q.lc_max, q.hidden_coeff) == (25.0, 8, 75.0, 225.0, 1.0)


@pytest.mark.parametrize(
    "field",
    ["kT", "persistence_length", "alpha0", "beta0", "alpha_end", "dx_break", "dx_form", "dx_end"],
)
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_polymer_params_reject_bad_values(field, value):
    with pytest.raises(ValueError, match=field) as err:
        sb.PolymerParams(**{field: value})
    assert repr(value) in str(err.value) or "nan" in str(err.value)


@pytest.mark.parametrize("value", [0.0, 1.0, 1.5, -0.1, math.nan])
def test_z_reg_must_lie_in_open_unit_interval(value):
    with pytest.raises(ValueError, match="z_reg"):
        sb.PolymerParams(z_reg=value)


def test_temperature_checked():
    with pytest.raises(ValueError, match="temperature"):
        sb.PolymerParams.at_temperature(-3.0)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"density": 0.0}, "density"),
        ({"density": math.nan}, "density"),
        ({"n_bonds": -1}, "n_bonds"),
        ({"n_bonds": 2.5}, "n_bonds"),
        ({"lc_min": -5.0}, "lc_min"),
        ({"lc_min": 300.0}, "lc_min"),
        ({"hidden_coeff": 0.0}, "hidden_coeff"),
    ],
)
def test_population_params_reject_bad_values(kwargs, field):
    with pytest.raises(ValueError, match=field):
        sb.PopulationParams(**kwargs)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"dt_min": 0.0}, "dt_min"),
        ({"dt_max": -1.0}, "dt_max"),
        ({"event_tol": math.nan}, "event_tol"),
        ({"growth": 0.5}, "growth"),
        ({"dt_min": 1.0, "dt_max": 0.1}, "dt_min"),
        ({"max_steps": 1}, "max_steps"),
    ],
)
def test_solver_params_reject_bad_values(kwargs, field):
    with pytest.raises(ValueError, match=field):
        sb.SolverParams(**kwargs)


def test_params_are_pytrees_that_vmap_and_differentiate():
    p = sb.PolymerParams()
    leaves = jax.tree_util.tree_leaves(p)
    assert len(leaves) == 12  # every number is a leaf; `formation` and `kinetics` are static
    batched = jax.vmap(lambda b: sb.wlc_force(10.0, 100.0, eqx_replace(p, b)))(
        jnp.array([0.1, 0.2])
    )
    assert float(batched[0]) == pytest.approx(2 * float(batched[1]))
    g = jax.grad(lambda b: sb.wlc_force(10.0, 100.0, eqx_replace(p, b)))(0.1)
    assert float(g) == pytest.approx(-float(sb.wlc_force(10.0, 100.0, p)) / 0.1)


def eqx_replace(p, b):
    import equinox as eqx

    return eqx.tree_at(lambda q: q.persistence_length, p, b)


def test_entry_points_need_float64():
    import subprocess
    import sys

    code = (
        "import jax, sbhl_jax as sb\n"
        "try:\n"
        "    sb.sample_population(jax.random.PRNGKey(0), 3, 2)\n"
        "except RuntimeError as e:\n"
        "    print('float64' in str(e))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={"JAX_ENABLE_X64": "0", "PATH": "/usr/bin:/bin", "JAX_PLATFORMS": "cpu"},
    )
    assert out.stdout.strip() == "True"


@pytest.mark.parametrize(
    "build, error, message",
    [
        (
            lambda: sb.PopulationParams(density="10"),
            TypeError,
            "PopulationParams.density must be a number, got '10'",
        ),
        (
            lambda: sb.PolymerParams(alpha0=None),
            TypeError,
            "PolymerParams.alpha0 must be a number, got None",
        ),
        (
            lambda: sb.FibrilParams(n_blocks=3.5),
            TypeError,
            "FibrilParams.n_blocks must be an integer, got 3.5",
        ),
        (
            lambda: sb.FibrilParams(n_blocks=1),
            ValueError,
            "FibrilParams.n_blocks must be >= 2, got 1",
        ),
        (
            lambda: sb.FibrilParams(side="wide"),
            TypeError,
            "FibrilParams.side must be a number, got 'wide'",
        ),
        (
            lambda: sb.PopulationParams(n_bonds=2.0),
            TypeError,
            "PopulationParams.n_bonds must be an integer, got 2.0",
        ),
        (
            lambda: sb.SolverParams(max_trials=1.5e5),
            TypeError,
            "SolverParams.max_trials must be an integer, got 150000.0",
        ),
        (
            lambda: sb.ChainConfig(output_rows=-1),
            ValueError,
            "ChainConfig.output_rows must be >= 2, got -1",
        ),
        (
            lambda: sb.ChainConfig(output_rows=10.0),
            TypeError,
            "ChainConfig.output_rows must be an integer, got 10.0",
        ),
        (
            lambda: sb.ChainConfig(max_polymers_per_block=0),
            ValueError,
            "ChainConfig.max_polymers_per_block must be >= 1",
        ),
        (
            lambda: sb.ChainConfig(population={"density": 3}),
            TypeError,
            "ChainConfig.population must be a PopulationParams, got dict {'density': 3}",
        ),
        (
            lambda: sb.ChainConfig(fibril=sb.PolymerParams()),
            TypeError,
            "ChainConfig.fibril must be a FibrilParams",
        ),
        (
            lambda: sb.DynamicParams(guide=1),
            TypeError,
            "DynamicParams.guide must be True or False, got 1",
        ),
        (
            lambda: sb.DynamicParams(stop_at_detachment="yes"),
            TypeError,
            "DynamicParams.stop_at_detachment must be True or False, got 'yes'",
        ),
        (
            lambda: sb.DynamicParams(follow_runaway=np.float64(1.0)),
            TypeError,
            "DynamicParams.follow_runaway must be True or False, got 1.0",
        ),
        (
            lambda: sb.PolymerParams(kT=np.float64(-1.0)),
            ValueError,
            "PolymerParams.kT must be finite and > 0, got -1.0",
        ),
    ],
)
def test_constructors_check_types_and_name_field_and_value(build, error, message):
    """Refused where the object is built, naming field and value as typed (no np.float64(...))."""
    with pytest.raises(error) as err:
        build()
    assert message in str(err.value)
    assert "np." not in str(err.value)


@pytest.mark.parametrize(
    "waypoints, message",
    [
        ((100.0, float("nan")), "PullParams.waypoints[1] must be finite and >= 0 nm, got nan"),
        ((100.0, -40.0), "PullParams.waypoints[1] must be finite and >= 0 nm, got -40.0"),
        ((100.0, 100.0), "PullParams.waypoints[1] repeats waypoints[0]"),
        ((0.0, 50.0), "PullParams.waypoints[0] must be > 0 nm"),
    ],
)
def test_pull_waypoints_checked(waypoints, message):
    from sbhl_jax.runs.runfile import PullParams

    with pytest.raises(ValueError) as err:
        PullParams(waypoints=waypoints)
    assert message in str(err.value)
    assert PullParams(waypoints=(100.0, 40.0, 300.0)).waypoints == (100.0, 40.0, 300.0)


DEFAULT_CACHE_RUN = """
import jax
jax.config.update("jax_enable_x64", True)
import sbhl_jax as sb
before = jax.config.jax_compilation_cache_dir
sb.sample_population(jax.random.PRNGKey(0), 2, 2)  # an entry point
print("CACHE", before, jax.config.jax_compilation_cache_dir)
"""


@pytest.mark.parametrize(
    "env, expect",
    [
        ({"SBHL_CACHE_DIR": "{tmp}/sbhl"}, "None {tmp}/sbhl"),  # the library's default
        ({"SBHL_CACHE_DIR": "off"}, "None None"),  # switched off
        # a cache the user configured is left as it is
        (
            {"SBHL_CACHE_DIR": "{tmp}/sbhl", "JAX_COMPILATION_CACHE_DIR": "{tmp}/own"},
            "{tmp}/own {tmp}/own",
        ),
    ],
)
def test_entry_points_turn_the_default_cache_on_unless_off_or_configured(env, expect, tmp_path):
    """In a new process: the first entry point turns on the persistent compilation cache in
    the default folder; `SBHL_CACHE_DIR=off` and a configured cache are respected."""
    import os
    import subprocess
    import sys

    full = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    full.update({k: v.format(tmp=tmp_path) for k, v in env.items()})
    out = subprocess.run(
        [sys.executable, "-c", DEFAULT_CACHE_RUN],
        env=full,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    line = out.stdout.split("CACHE", 1)[1].strip()
    assert line == expect.format(tmp=tmp_path)
