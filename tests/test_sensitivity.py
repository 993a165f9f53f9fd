"""Derivatives of chain runs (`sb.sensitivity`, study/derivatives.py): the pathwise
derivatives of the crack metrics against central differences of runs with the same key,
the host functions' differences against the tangents read directly, the run's numbers
against `simulate`'s, the metrics with no derivative, and bad input."""

import dataclasses

import jax
import numpy as np
import pytest
from conftest import switching_chain, yielding_chain

import sbhl_jax as sb
from sbhl_jax.study.derivatives import with_values
from sbhl_jax.study.rundir import result_arrays

#: tolerances 10x tighter than the chain's defaults: at those (2e-3) the central
#: differences of the stable speed and the dissipated energy carry 1-6 % of step-control
#: noise; at 2e-4 they agree with the derivatives within 1 %
TOL = 2e-4
WRT = ("polymer.persistence_length", "population.lc_max", "loading.speed")
KEY = jax.random.PRNGKey(1)


def reduced_config():
    """10 blocks of 40 polymers: the crack crosses the chain in a stable regime."""
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=10, length=200.0),
        population=sb.PopulationParams(density=2.0, n_bonds=3),
        loading=sb.LoadingParams(duration=0.3),
        solver=sb.SolverParams(dt_max=5e-4, event_tol=TOL, release_tol=TOL, integration_tol=TOL),
    )


@pytest.fixture(scope="module")
def sens():
    return sb.sensitivity(
        reduced_config(),
        KEY,
        wrt=WRT,
        metrics=("initiation_time", "stable_speed", "dissipated_energy", "peak_interface_force"),
    )


@pytest.mark.slow
def test_derivatives_of_the_crack_metrics_match_central_differences_with_the_same_key(sens):
    config = reduced_config().resolved()
    h = 0.01  # relative; 0.3 % gives the same within 0.3 % (measured)
    for path in WRT:
        theta = sens.parameters[path]
        up, down = (
            sb.crack_metrics(sb.simulate(with_values(config, (path,), [theta * (1 + s * h)]), KEY))
            for s in (1, -1)
        )
        for metric, name in (
            ("initiation_time", "initiation_time"),
            ("stable_speed", "stable_speed"),
            ("dissipated_energy", "energy_dissipated"),
        ):
            cd = (up[name] - down[name]) / (2 * h * theta)
            # measured: initiation 0.01 %, dissipated energy 0.2 %, stable speed 1 %
            np.testing.assert_allclose(
                sens[metric][path], cd, rtol=0.03, err_msg=f"{metric}/{path}"
            )
            assert sens.elasticities[metric][path] == pytest.approx(
                sens[metric][path] * theta / sens.values[metric]
            )


def test_the_host_metrics_difference_equals_the_tangents_read_directly(sens):
    """The metrics' derivatives go through `crack_metrics` by a central difference of 1e-6
    along the tangent: exact to rounding where the metric reads one number."""
    n = int(sens.result.n_outputs)
    for path in WRT:
        d = sens.tangents[path]
        np.testing.assert_allclose(sens["initiation_time"][path], d.block_detach_time[0], rtol=1e-7)
        np.testing.assert_allclose(
            sens["dissipated_energy"][path], d.energy["dissipated"][n - 1], rtol=1e-7
        )


def test_the_run_carrying_the_tangents_has_the_numbers_of_simulate(sens):
    plain = result_arrays(sb.simulate(reduced_config(), KEY))
    carried = result_arrays(sens.result)
    assert plain.keys() == carried.keys()
    for name, a in plain.items():
        a, b = np.asarray(a), np.asarray(carried[name])
        if a.dtype.kind != "f":  # the same steps, events and outcomes
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:  # another program: XLA orders some sums otherwise
            scale = np.nanmax(np.abs(a)) if np.isfinite(a).any() else 0.0
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-8 * scale, err_msg=name)


def test_a_force_read_at_a_fixed_time_has_no_derivative_but_a_reason(sens):
    assert np.isfinite(sens.values["peak_interface_force"])
    assert all(np.isnan(d) for d in sens["peak_interface_force"].values())
    assert "fixed time" in sens.reasons["peak_interface_force"]
    assert set(sens.reasons) == {"peak_interface_force"}  # the others are defined
    assert "peak_interface_force" in sens.table()


@pytest.mark.slow
def test_tangents_pass_the_switch_to_the_dynamic_solver():
    """A thin unmineralized fibril switches near yield; the tangents of the run's
    dissipated energy pass the quasistatic chunks, the switch and the dynamic chunks, and a
    metric the run does not define is NaN with its reason."""
    s = sb.sensitivity(
        switching_chain(),
        jax.random.PRNGKey(0),
        wrt=("polymer.alpha0",),
        metrics=("initiation_time", "dissipated_energy", "critical_length"),
    )
    assert np.isfinite(s.result.switch_time)
    assert np.isfinite(s["dissipated_energy"]["polymer.alpha0"])
    assert np.isnan(s["initiation_time"]["polymer.alpha0"])
    assert s.reasons["initiation_time"] == "no block detached in this run"
    assert "whole number of blocks" in s.reasons["critical_length"]


@pytest.mark.slow
def test_metrics_that_a_yielding_fibril_decides_have_no_derivative_but_a_reason():
    """A thin mineralized fibril yields and flows until the interface lets go (as in
    tests/test_dynamic.py): the crack starts in the dynamic phase, whose detachments are
    recorded at the ends of its steps, and the fibril's plastic work follows its slips;
    both come back NaN with the reason, not as the zero or jump-blind numbers the tangents
    would give."""
    s = sb.sensitivity(
        yielding_chain(),
        jax.random.PRNGKey(0),
        wrt=("polymer.persistence_length",),
        metrics=("initiation_time", "dissipated_energy"),
    )
    assert float(s.values["initiation_time"]) > float(s.result.switch_time)
    for m, why in (("initiation_time", "dynamic phase"), ("dissipated_energy", "slips")):
        assert np.isfinite(s.values[m])
        assert np.isnan(s[m]["polymer.persistence_length"])
        assert np.isnan(s.elasticities[m]["polymer.persistence_length"])
        assert why in s.reasons[m]


@pytest.mark.parametrize(
    "wrt, message",
    [
        ("polymer.nope", "PolymerParams has no field 'nope'"),
        ("chain.speed", "no group 'chain'"),
        ("speed", "is not a path 'group.field'"),
        ("population.n_bonds", "population.n_bonds"),
        ("polymer.formation", "polymer.formation"),
        ("fibril.n_blocks", "fibril.n_blocks"),
        ("solver.event_tol", "carry no derivative"),
        ("population.density", "round(D·a)"),
    ],
)
def test_a_bad_wrt_path_is_refused_before_any_work(wrt, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        sb.sensitivity(reduced_config(), KEY, wrt=[wrt])


def test_bad_metrics_and_repeated_paths_are_refused():
    with pytest.raises(ValueError, match="unknown metric 'speed'"):
        sb.sensitivity(reduced_config(), KEY, wrt=WRT, metrics=["speed"])
    with pytest.raises(ValueError, match="twice"):
        sb.sensitivity(reduced_config(), KEY, wrt=["polymer.alpha0", "polymer.alpha0"])
    with pytest.raises(TypeError, match="ChainConfig"):
        sb.sensitivity(dataclasses.asdict, KEY)


@pytest.mark.slow
def test_calibration_by_gradient_recovers_the_parameters_of_a_run():
    """Two parameters from two targets: the initiation time and the dissipated energy of a
    run at lc_max x 0.9 and v_0 x 1.15 (the same key), found from the defaults by Newton
    steps on the sensitivities (one parameter for one target at paper scale:
    experiments/gradient_timing.py)."""
    config = reduced_config().resolved()
    wrt = ("population.lc_max", "loading.speed")
    truth = [config.population.lc_max * 0.9, config.loading.speed * 1.15]
    target = sb.crack_metrics(sb.simulate(with_values(config, wrt, truth), KEY))
    fit = sb.calibrate(
        config,
        KEY,
        {
            "initiation_time": target["initiation_time"],
            "dissipated_energy": target["energy_dissipated"],
        },
        wrt,
        rtol=1e-4,
    )
    assert fit.converged and fit.runs <= 5
    np.testing.assert_allclose([fit.parameters[p] for p in wrt], truth, rtol=0.01)


def test_calibrate_refuses_what_it_cannot_solve_before_any_work():
    config = reduced_config()
    with pytest.raises(ValueError, match="2 targets need as many parameters"):
        sb.calibrate(config, KEY, {"initiation_time": 0.1, "stable_speed": 1e4}, ["loading.speed"])
    with pytest.raises(ValueError, match="has no derivative"):
        sb.calibrate(config, KEY, {"peak_interface_force": 100.0}, ["loading.speed"])
    with pytest.raises(ValueError, match="finite and > 0"):
        sb.calibrate(config, KEY, {"initiation_time": -1.0}, ["loading.speed"])
    with pytest.raises(ValueError, match="max_runs"):
        sb.calibrate(config, KEY, {"initiation_time": 0.1}, ["loading.speed"], max_runs=0)


def test_the_initiation_time_alone_comes_from_the_edge_blocks_polymers(sens):
    """Where the initiation time is the only metric with a derivative, the plain run logs
    its accepted steps and block 0's polymers, whose extension the edge imposes, are stepped
    again through them with the tangents: the derivatives of the run that carries the
    tangents of every polymer, and `simulate`'s numbers."""
    edge = sb.sensitivity(
        reduced_config(), KEY, wrt=WRT, metrics=("initiation_time", "critical_length")
    )
    assert edge.tangents is None and sens.tangents is not None
    assert edge.values["initiation_time"] == sens.values["initiation_time"]
    for path in WRT:  # measured: within 2e-10
        np.testing.assert_allclose(
            edge["initiation_time"][path], sens["initiation_time"][path], rtol=1e-8
        )
    assert set(edge.reasons) == {"critical_length"}
    plain, carried = result_arrays(sb.simulate(reduced_config(), KEY)), result_arrays(edge.result)
    for name, a in plain.items():
        a, b = np.asarray(a), np.asarray(carried[name])
        if a.dtype.kind != "f":
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            scale = np.nanmax(np.abs(a)) if np.isfinite(a).any() else 0.0
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-8 * scale, err_msg=name)
    # the programs of the fixture's run: no compile
    full = sb.sensitivity(
        reduced_config(), KEY, wrt=WRT, metrics=("initiation_time",), full_tangents=True
    )
    assert full.tangents is not None
    assert full["initiation_time"] == sens["initiation_time"]
