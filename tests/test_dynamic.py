"""Dynamic Newmark-beta solver: closed forms, convergence order, energy,
switching from the quasistatic solver, and agreement of the two solvers (T7)."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fast_dynamic_chain, switching_chain, yielding_chain

import sbhl_jax as sb
from sbhl_jax.chain.dynamic import kinetic_energy, newmark_step
from sbhl_jax.params import DynamicParams
from sbhl_jax.runs import programs
from sbhl_jax.study import metrics

SCHEMES = ("newton", "predictor_corrector")


def _linear(k_diag, k_off):
    """evaluate(u) for F = -K u with a symmetric tridiagonal K."""
    k_diag = jnp.asarray(k_diag)
    k_off = jnp.asarray(k_off)
    lower = jnp.concatenate([jnp.zeros(1), -k_off])
    upper = jnp.concatenate([-k_off, jnp.zeros(1)])

    def evaluate(u):
        ku = k_diag * u
        ku = ku.at[1:].add(k_off * u[:-1]).at[:-1].add(k_off * u[1:])
        return -ku, jnp.max(jnp.abs(ku)) + 1.0, (lower, -k_diag, upper)

    return evaluate


def _integrate(evaluate, u0, v0, mass, dt, n_steps, params):
    a0 = evaluate(u0)[0] / mass

    def body(c, _):
        u, v, a = c
        s = newmark_step(evaluate, u, v, a, dt, mass, params)
        return (s.u, s.velocity, s.acceleration), (s.u, s.velocity, s.converged)

    _, (us, vs, conv) = jax.lax.scan(body, (u0, v0, a0), None, length=n_steps)
    return us, vs, conv


@pytest.mark.parametrize("scheme", SCHEMES)
def test_oscillator_closed_form_second_order(scheme):
    # m ü = -k u, u(0) = 1: u = cos(ω t); Newmark's error at a fixed time ∝ Δt²
    k, m, t_end = 4.0, 1.0, 2.0
    p = DynamicParams(scheme=scheme, corrector_rtol=1e-13, newton_rtol=1e-13)
    evaluate = _linear([k], [])
    counts = np.array([50, 100, 200, 400])
    errors = []
    for n_steps in counts:
        us, _, conv = _integrate(
            evaluate, jnp.ones(1), jnp.zeros(1), m, t_end / n_steps, int(n_steps), p
        )
        assert bool(jnp.all(conv))
        errors.append(abs(float(us[-1, 0]) - np.cos(np.sqrt(k / m) * t_end)))
    slope = np.polyfit(np.log(counts), np.log(errors), 1)[0]
    assert -2.1 < slope < -1.9, (errors, slope)
    assert errors[-1] < 3e-5


@pytest.mark.parametrize("scheme", SCHEMES)
def test_linear_chain_conserves_energy(scheme):
    # a free-free chain of 12 unit masses on unit springs, grounded at one end by a
    # weak spring; average acceleration conserves the discrete energy of a linear system
    n, k, m = 12, 1.0, 1.0
    k_diag = np.full(n, 2 * k)
    k_diag[-1] = k  # free end
    k_diag[0] = k + 0.1 * k
    evaluate = _linear(k_diag, np.full(n - 1, k))
    u0 = jnp.asarray(np.random.default_rng(0).normal(size=n))
    # Newton is exact on a linear system; the fixed-point corrector stops at a relative
    # change of corrector_rtol, and at the paper's 1e-6 the energy drifts by 6e-5 over
    # 10⁴ steps: the drift is the corrector's tolerance, not Newmark's
    p = DynamicParams(scheme=scheme, corrector_rtol=1e-10)
    us, vs, conv = _integrate(evaluate, u0, jnp.zeros(n), m, 0.1, 10_000, p)
    assert bool(jnp.all(conv))

    def energy(u, v):
        f = evaluate(u)[0]
        return 0.5 * m * jnp.sum(v**2) - 0.5 * jnp.dot(u, f)

    e0 = float(energy(u0, jnp.zeros(n)))
    drift = np.max(np.abs(np.asarray(jax.vmap(energy)(us, vs)) - e0)) / e0
    assert drift < 1e-6, drift


def _small_chain(**kw):
    fib = dict(n_blocks=6, length=120.0, mineralization=1.0)
    fib.update(kw.pop("fibril", {}))
    pop = dict(density=1.5, n_bonds=2)
    pop.update(kw.pop("population", {}))
    return sb.ChainConfig(
        fibril=sb.FibrilParams(**fib), population=sb.PopulationParams(**pop), **kw
    )


@pytest.mark.slow
def test_dynamic_run_energy_balance_with_events():
    # dynamic from t = 0 at a high pulling speed, through every event to full detachment
    cfg = fast_dynamic_chain(5e-3)
    res = sb.simulate(cfg, jax.random.PRNGKey(1))
    k = int(res.n_outputs)
    assert int(res.dynamic_result) == 0
    assert np.all(np.asarray(res.mode[1:k]) == 1)  # row 0 is the initial state
    assert int(res.n_attached[k - 1]) == 0  # ran through every event
    w = float(res.energy["external_work"][k - 1])
    err = float(res.energy["balance_error"][k - 1])
    assert w > 0 and abs(err) <= 1e-3 * w, (err, w)
    assert float(res.energy["dissipated_polymers"][k - 1]) > 0.5 * w
    # the same run told to stop at the first block lost ends exactly there, on the same
    # programs (the switch is traced, not static)
    compiled = programs.dynamic_chunk.n_compiled()
    stop = sb.simulate(
        eqx.tree_at(
            lambda c: c.dynamic, cfg, DynamicParams(**{**_dyn_kw(cfg), "stop_at_detachment": True})
        ),
        jax.random.PRNGKey(1),
    )
    first = float(np.nanmin(np.asarray(res.block_detach_time)))
    ks = int(stop.n_outputs)
    assert float(stop.time[ks - 1]) == pytest.approx(first, rel=1e-12)
    assert int(np.sum(np.isfinite(np.asarray(stop.block_detach_time)))) >= 1
    assert int(stop.n_attached[ks - 1]) > 0
    assert programs.dynamic_chunk.n_compiled() == compiled


def _dyn_kw(cfg):
    return {f.name: getattr(cfg.dynamic, f.name) for f in dataclasses.fields(cfg.dynamic)}


@pytest.mark.slow
def test_quasistatic_and_dynamic_agree_in_stable_regime():
    # T7 (Fig. A2.1): the same chain, both solvers, elastic fibril: the same polymers
    # rupture at the same times and extensions, i.e. the same force-extension history
    base = dict(
        loading=sb.LoadingParams(speed=1e5, duration=3e-3),
        solver=sb.SolverParams(dt_max=5e-4, output_interval=1e-5),
    )
    qs = sb.simulate(
        _small_chain(**base, dynamic=DynamicParams(mode="quasistatic")), jax.random.PRNGKey(2)
    )
    dy = sb.simulate(
        _small_chain(
            **base,
            dynamic=DynamicParams(
                mode="dynamic", max_duration=3e-3, output_interval=1e-5, output_rows=400
            ),
        ),
        jax.random.PRNGKey(2),
    )
    # the whole rupture history: every loop release and end-bond rupture of every
    # polymer happens at the same time and extension in both (the interface force
    # is a sawtooth of these events, so sampled curves are compared through them)
    et_q, et_d = np.asarray(qs.event_time), np.asarray(dy.event_time)
    ex_q, ex_d = np.asarray(qs.event_extension), np.asarray(dy.event_extension)
    np.testing.assert_array_equal(np.isnan(et_q), np.isnan(et_d))
    hit = ~np.isnan(et_q)
    assert hit.sum() > 300
    # (both solvers place an event within event_tol = 1e-3 of its threshold integral;
    # measured: 3.7e-4 relative in time and extension over 540 events)
    np.testing.assert_allclose(et_d[hit], et_q[hit], rtol=1e-3)
    np.testing.assert_allclose(ex_d[hit], ex_q[hit], rtol=1e-3)
    np.testing.assert_allclose(
        np.asarray(dy.block_detach_time), np.asarray(qs.block_detach_time), rtol=1e-4
    )


@pytest.mark.slow
def test_switch_near_yield_fibril_breaks_first():
    # T6 on a reduced chain: unmineralized, a thin fibril (yield force 0.12 µN) on a
    # dense polymer layer that holds more: the quasistatic run switches to dynamic
    # at (1 - δ) ε_y; only the first spring yields and breaks, the rest unload
    # elastically, and no block detaches (the mineralized test's chain, unmineralized;
    # no max_duration: the default dynamic phase runs until the fibril has failed)
    cfg = yielding_chain(mineralization=0.0, dynamic=DynamicParams(settle_time=2e-10))
    res = sb.simulate(cfg, jax.random.PRNGKey(0))
    k = int(res.n_outputs)
    assert int(res.result) == int(sb.RESULTS.switched)
    assert int(res.dynamic_result) == 0
    assert int(res.ending) == sb.ENDINGS.fibril_failed
    # a capped dynamic phase says so instead
    # (and with a buffer of 8 rows for some 10⁴ output times it keeps its whole history,
    # thinned, the last step included)
    # (the same fibril on the sparser layer of `switching_chain`, D = 10/nm)
    capped = sb.simulate(switching_chain(), jax.random.PRNGKey(0))
    assert int(capped.ending) == sb.ENDINGS.time_limit and np.isnan(float(capped.break_time))
    kc = int(capped.n_outputs)
    t_c, mode_c = np.asarray(capped.time[:kc]), np.asarray(capped.mode[:kc])
    assert np.all(np.diff(t_c) > 0) and 4 <= np.sum(mode_c == 1) <= 8
    assert t_c[-1] == pytest.approx(float(capped.switch_time) + 1e-9, rel=1e-12)
    assert float(capped.stats["dynamic_output_interval"]) >= 2e-13
    t_switch, t_break = float(res.switch_time), float(res.break_time)
    assert np.isfinite(t_switch) and np.isfinite(t_break) and t_break > t_switch
    mode = np.asarray(res.mode[:k])
    assert mode[0] == 0 and mode[-1] == 1 and np.all(np.diff(mode) >= 0)
    s = np.asarray(res.spring_force[:k])
    yield_force = float(cfg.fibril.yield_force)
    assert np.max(s[:, 1:]) < yield_force  # springs 1.. stay elastic
    assert s[-1, 0] == 0.0  # spring 0 broken
    assert np.all(np.isnan(np.asarray(res.block_detach_time)[1:]))  # no crack along the interface
    u = np.asarray(res.block_displacement[:k])
    dyn = mode == 1
    assert np.all(u[-1, 1:] < np.max(u[dyn][:, 1:], axis=0))  # blocks 1.. unload
    # steps land within jump_tol past the slips and the failure (measured 3.0e-4 of W;
    # 7.7e-4 where a step may end anywhere past them)
    w = float(res.energy["external_work"][k - 1])
    assert abs(float(res.energy["balance_error"][k - 1])) <= 5e-4 * w


def test_kinetic_energy_counts_free_blocks():
    cfg = _small_chain().resolved()
    v = jnp.arange(6.0) * 1e9  # nm/s
    # abs=0: the default absolute tolerance of approx (1e-12) would accept anything here
    assert float(kinetic_energy(v, cfg)) == pytest.approx(
        0.5 * float(cfg.fibril.block_mass) * float(jnp.sum(v[1:] ** 2)), rel=1e-12, abs=0
    )


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(mode="fast"), "mode"),
        (dict(scheme="rk4"), "scheme"),
        (dict(dt_initial=-1.0), "dt_initial"),
        (dict(corrector_rtol=0.0), "corrector_rtol"),
        (dict(switch_margin=1.5), "switch_margin"),
        (dict(dt_min=1e-3, dt_max=1e-6), "dt_min"),
        (dict(growth=0.5), "growth"),
        (dict(held_rtol=0.0), "held_rtol"),
        (dict(held_dt=-1e-9), "held_dt"),
    ],
)
def test_bad_dynamic_params(kw, field):
    with pytest.raises(ValueError, match=field):
        DynamicParams(**kw)


@pytest.mark.slow
def test_unconverged_step_at_floor_names_time_and_block():
    # the fixed-point corrector cannot converge with steps far above sqrt(m/k), and
    # the floor forbids halving: the run stops with an error, never NaN
    cfg = _small_chain(
        loading=sb.LoadingParams(speed=1e5, duration=1e-3),
        dynamic=DynamicParams(
            mode="dynamic", scheme="predictor_corrector", dt_initial=1e-8, dt_min=1e-8
        ),
    )
    with pytest.raises(RuntimeError, match=r"dynamic phase.*t = .* s, block \d+"):
        sb.simulate(cfg, jax.random.PRNGKey(0))


def _runaway_config(follow):
    # 10 blocks of 20 nm, 20 polymers each: the crack starts at ~0.0178 s and, with
    # seed 2, runs away (SPEC 8, window 1) at its fourth jump
    return sb.ChainConfig(
        fibril=sb.FibrilParams(n_blocks=10, length=200.0),
        population=sb.PopulationParams(density=1.0, n_bonds=1),
        loading=sb.LoadingParams(duration=0.3, speed=1e4),
        dynamic=DynamicParams(
            follow_runaway=follow, runaway_window=1, output_interval=1e-5, output_rows=3000
        ),
    )


@pytest.mark.slow
def test_runaway_crack_is_followed_dynamically_to_full_detachment():
    key = jax.random.PRNGKey(2)
    qs = sb.simulate(_runaway_config(False), key)
    dy = sb.simulate(_runaway_config(True), key)
    m_qs = sb.crack_metrics(qs, window=1, method="runaway")
    assert m_qs["dynamic_onset"] == "runaway"
    # the online rule switches at the very jump the offline metric says ends the regime
    t_j, _ = metrics.exact_crack_jumps(qs.block_detach_time, qs.block_length)
    i_run = np.searchsorted(t_j, m_qs["critical_time"]) + 1
    assert int(dy.result) == sb.RESULTS.runaway
    # the switch comes at the end of the step holding that jump (jump times are
    # interpolated within steps), before the next one
    assert t_j[i_run] <= float(dy.switch_time)
    assert i_run + 1 == len(t_j) or float(dy.switch_time) < t_j[i_run + 1]
    # the dynamic phase carries the crack to the free end
    k = int(dy.n_outputs)
    assert int(dy.dynamic_result) == 0 and int(dy.n_attached[k - 1]) == 0
    assert np.all(np.asarray(dy.mode[:k])[np.asarray(dy.time[:k]) > float(dy.switch_time)] == 1)
    assert abs(float(dy.energy["balance_error"][k - 1])) <= 1e-3 * float(
        dy.energy["external_work"][k - 1]
    )
    # at mm/s against km/s waves inertia changes nothing: the dynamic crack speed is the
    # quasistatic one (to the event tolerance, 1e-3 per event)
    m_dy = sb.crack_metrics(dy, window=1, method="runaway")
    assert np.isfinite(m_dy["dynamic_speed"]) and np.isnan(m_qs["dynamic_speed"])
    assert m_dy["dynamic_speed"] == pytest.approx(m_qs["runaway_speed"], rel=1e-2)
    assert m_dy["critical_length"] == m_qs["critical_length"]


def test_a_full_dynamic_output_buffer_keeps_its_first_and_newest_rows():
    from sbhl_jax.chain.dynamic import _thin_when_full

    rows = 10
    out = {"time": jnp.arange(rows, dtype=float), "u": jnp.arange(2 * rows).reshape(rows, 2)}
    thinned = _thin_when_full(out, jnp.asarray(rows), jnp.asarray(1e-11), rows)
    assert int(thinned["n_out"]) == 5 and float(thinned["dt_out"]) == 2e-11
    np.testing.assert_array_equal(thinned["out"]["time"][:5], [0, 3, 5, 7, 9])
    np.testing.assert_array_equal(thinned["out"]["u"][4], [18, 19])
    odd = _thin_when_full({"time": jnp.arange(9.0)}, jnp.asarray(9), jnp.asarray(1.0), 9)
    np.testing.assert_array_equal(odd["out"]["time"][: int(odd["n_out"])], [0, 4, 6, 8])
    same = _thin_when_full(out, jnp.asarray(rows - 1), jnp.asarray(1e-11), rows)
    assert int(same["n_out"]) == rows - 1 and float(same["dt_out"]) == 1e-11


@pytest.mark.slow
def test_a_yielding_mineralized_fibril_is_followed_to_the_end_of_its_run():
    # a thin mineralized fibril on a dense layer: the interface holds more than the yield
    # force, so the first spring yields and flows plastically, slip after slip, while the
    # interface creeps. Each slip is followed dynamically for `relax_transits` transit
    # times, the chain between slips by equilibrium steps: the run reaches its ending
    # (here every polymer lets go) in some 10⁴ steps, where Newmark steps alone covered
    # 0.8 ms of the 124 ms in 10⁵ steps at ~1e-12 s
    cfg = yielding_chain()
    res = sb.simulate(cfg, jax.random.PRNGKey(0))
    k = int(res.n_outputs)
    assert int(res.result) == int(sb.RESULTS.switched) and int(res.dynamic_result) == 0
    assert int(res.ending) in (sb.ENDINGS.detached, sb.ENDINGS.fibril_failed)
    fib = cfg.resolved().fibril
    u = np.asarray(res.block_displacement[:k])
    strain0 = (u[:, 0] - u[:, 1]) / float(fib.block_length)
    # yielded, and slipped through several teeth of 0.02
    assert np.max(strain0) > float(fib.yield_strain) + 3 * float(fib.tooth)
    steps = int(res.stats["dynamic_trial_steps"])
    equilibria = int(res.stats["dynamic_equilibrium_steps"])
    assert equilibria > 0 and steps < 50_000, (steps, equilibria)
    # the ringing after the slips runs held (tests/test_held.py), and no catch-up of a
    # held segment met a rupture (the hold's bound)
    assert int(res.stats["dynamic_held_steps"]) > 0
    assert int(res.stats["dynamic_held_events"]) == 0
    e = res.energy
    w = float(e["external_work"][k - 1])
    # the ringing each hand-over leaves behind is booked as relaxation (K + ½ r·(-J)⁻¹ r):
    # measured 3.7e-4 of W; without that booking the balance errs by 2.1e-3
    assert abs(float(e["balance_error"][k - 1])) <= 1e-3 * w
    switch = int(np.argmax(np.asarray(res.mode[:k]) == 1))
    assert float(e["dissipated_relaxation"][k - 1]) > float(e["dissipated_relaxation"][switch])
    assert float(e["dissipated_fibril"][k - 1]) > 0.0
