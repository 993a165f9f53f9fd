"""AFM fitting: rate integrals, implicit rupture gradients, rupture likelihood, bundle mean, recovery."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad

import sbhl_jax as sb
from sbhl_jax.afm import losses, problem

TRUE = sb.PolymerParams(formation=False)
NAMES = ("persistence_length", "alpha0", "dx_break", "alpha_end", "dx_end")


def _with_log(params, log_values):
    return sb.PolymerParams(
        formation=False, **{n: jnp.exp(v) for n, v in zip(NAMES, log_values, strict=True)}
    )


def _fd_check(fn, x0, rel=1e-2, h=1e-5):
    """Central finite differences against jax.grad, entry by entry, within `rel`."""
    fn = jax.jit(fn)
    g = np.asarray(jax.jit(jax.grad(fn))(x0))
    for i in range(x0.shape[0]):
        e = jnp.zeros_like(x0).at[i].set(h)
        fd = (float(fn(x0 + e)) - float(fn(x0 - e))) / (2 * h)
        assert abs(g[i] - fd) <= rel * abs(fd) + 1e-8, (i, g[i], fd)
    return g


@pytest.mark.slow
def test_hazard_integral_matches_quadrature_in_extension():
    """∫ α0 e^{FΔx/kT} dt along Eq. (1), by the ω-substitution, against scipy.quad in x."""
    la, v = 150.0, 1e3
    for f_a, f_b in [(0.0, 100.0), (30.0, 180.0)]:
        h = losses.hazard_integral(
            jnp.array(f_a),
            jnp.array(f_b),
            TRUE.alpha0,
            TRUE.dx_break,
            jnp.array(la),
            TRUE,
            v,
            jnp.inf,
        )
        xa, xb = (float(sb.wlc_extension(f, la, TRUE)) for f in (f_a, f_b))

        def rate(x):
            return TRUE.alpha0 * np.exp(float(sb.wlc_force(x, la, TRUE)) * TRUE.dx_break / TRUE.kT)

        ref = quad(rate, xa, xb, epsabs=0, epsrel=1e-12, limit=200)[0] / v
        assert float(h) == pytest.approx(ref, rel=1e-5)


def _dhs(nu):
    return sb.PolymerParams(formation=False, kinetics="dhs", nu=nu, barrier_end=25.0)


@pytest.mark.slow
@pytest.mark.parametrize("nu", [0.5, 2.0 / 3.0])
def test_dhs_hazards_and_ruptures_match_quadrature(nu):
    """Under the DHS law the likelihood's hazard integrals (the ω-substitution with the
    law's ratio to Bell's at the nodes) agree with scipy.quad of k_break along Eq. (1)
    within 1e-9 (measured 5e-11; from 50 to 400 pN, a hazard of 4e3, 1.7e-3), and a
    predicted rupture is where the quadrature's hazard reaches its threshold."""
    from sbhl_jax.polymer.kinetics import k_break, k_end

    p, la, v = _dhs(nu), 150.0, 1e3

    def hazard(f_a, f_b, rate):
        xa, xb = (float(sb.wlc_extension(jnp.asarray(f), la, p)) for f in (f_a, f_b))
        g = lambda x: float(rate(sb.wlc_force(jnp.asarray(x), la, p), p))  # noqa: E731
        return quad(g, xa, xb, epsabs=0, epsrel=1e-12, limit=400)[0] / v

    for f_a, f_b in [(0.0, 100.0), (30.0, 180.0)]:
        h_s, h_e = losses.bond_hazards(jnp.array(f_a), jnp.array(f_b), jnp.array(la), p, v, jnp.inf)
        assert float(h_s) == pytest.approx(hazard(f_a, f_b, k_break), rel=1e-9)
        assert float(h_e) == pytest.approx(hazard(f_a, f_b, k_end), rel=1e-9)
    # two loops, then the end bond: N_b ∫ k_break dt = θ on the first segment
    lengths = jnp.array([la, la + 20.0, la + 40.0])
    f_star, _ = losses.predicted_ruptures(p, lengths, jnp.array([0.7, 1.3]), 0.9, v)
    assert 2.0 * hazard(0.0, float(f_star[0]), k_break) == pytest.approx(0.7, rel=1e-8)
    log_k = losses._log_rate(p.alpha0, f_star, p.dx_break, p.barrier_break, p)
    np.testing.assert_allclose(log_k, np.log(np.asarray(k_break(f_star, p))), rtol=1e-12)


@pytest.mark.slow
def test_dhs_likelihood_at_nu_one_is_bells():
    """kinetics="dhs" with ν = 1 gives Bell's hazards, rupture forces and negative
    log-likelihood, to rounding."""
    lengths = jnp.array([150.0, 170.0, 190.0])
    x = jnp.array([40.0, 90.0, 150.0])
    mask = jnp.array([True, True, True])
    bell, dhs = (losses.rupture_nll(q, lengths, x, mask, 1e3) for q in (TRUE, _dhs(1.0)))
    assert float(dhs) == pytest.approx(float(bell), rel=1e-13)
    th = (jnp.array([0.7, 1.3]), 0.9, 1e3)
    np.testing.assert_allclose(
        losses.predicted_ruptures(_dhs(1.0), lengths, *th)[0],
        losses.predicted_ruptures(TRUE, lengths, *th)[0],
        rtol=1e-12,
    )


def test_predicted_ruptures_match_pull():
    """Threshold condition solved per segment = the adaptive simulator's events (θ = 1)."""
    pop = sb.sample_population(jax.random.PRNGKey(3), 1, 4)
    res = sb.pull(pop, TRUE, 1000.0, 400.0)
    f_star, x_star = losses.predicted_ruptures(
        TRUE, pop.available_length_table()[0], jnp.ones(4), 1.0, 1000.0
    )
    # the simulator accepts threshold overshoots up to event_tol = 1e-3
    np.testing.assert_allclose(x_star, res.events.extension[0], rtol=2e-4)
    np.testing.assert_allclose(f_star, res.events.force[0], rtol=1e-3)


@pytest.fixture(scope="module")
def one_curve():
    """A noisy model curve (4 loops, θ drawn from Exp(1)) on a 0.25 nm grid."""
    pop = sb.sample_population(jax.random.PRNGKey(11), 1, 4)
    la = pop.available_length_table()[0]
    th = jax.random.exponential(jax.random.PRNGKey(5), (5,))
    _, x_star = losses.predicted_ruptures(TRUE, la, th[:4], th[4], 1000.0)
    x = jnp.arange(0.25, float(x_star[-1]) + 20.0, 0.25)
    f = losses.model_force(x, la, x_star, jnp.ones(5, bool), TRUE)
    f = f + 10.0 * jax.random.normal(jax.random.PRNGKey(6), x.shape)
    return {"la": la, "theta": th, "x_star": x_star, "x": x, "f": f}


@pytest.mark.slow
def test_force_curve_loss_gradient_matches_finite_differences(one_curve):
    """Ruptures by implicit differentiation of I(x*; θ) = θ_s, smooth weights τ."""
    c = one_curve
    n_g = len(NAMES)

    def loss(u):
        params = _with_log(TRUE, u[:n_g])
        return losses.predicted_force_curve_loss(
            params,
            jnp.exp(u[n_g:]),
            c["theta"][:4],
            c["theta"][4],
            1000.0,
            c["x"],
            c["f"],
            10.0,
            temperature=0.5,
        )

    # evaluate off the truth, where every gradient component is large
    u0 = jnp.concatenate(
        [jnp.log(jnp.array([getattr(TRUE, n) for n in NAMES])) + 0.05, jnp.log(c["la"]) - 0.01]
    )
    g = _fd_check(loss, u0)
    assert np.all(np.abs(g[:n_g]) > 1.0)  # the Bell parameters do move the ruptures


def test_rupture_nll_gradient_matches_finite_differences(one_curve):
    """The Bell first-passage likelihood is differentiable in rates and distances."""
    c = one_curve
    n_g = len(NAMES)
    mask = jnp.ones(5, bool)

    def nll(u):
        params = _with_log(TRUE, u[:n_g])
        return losses.rupture_nll(params, jnp.exp(u[n_g:]), c["x_star"], mask, 1000.0)

    u0 = jnp.concatenate([jnp.log(jnp.array([getattr(TRUE, n) for n in NAMES])), jnp.log(c["la"])])
    _fd_check(nll, u0 + 0.03)


def test_rupture_nll_is_the_first_passage_density():
    """One end bond, nothing else: exp(-NLL) integrates to 1 over the rupture extension."""
    la = jnp.array([100.0])
    xs = np.linspace(0.5, 99.0, 4000)
    nll = jax.jit(
        jax.vmap(lambda x: losses.rupture_nll(TRUE, la, x[None], jnp.ones(1, bool), 1000.0))
    )(jnp.asarray(xs))
    dens = np.exp(-np.asarray(nll))
    total = np.trapezoid(dens, xs)
    assert total == pytest.approx(1.0, abs=2e-3)


@pytest.mark.parametrize(
    "layout, kinetics",
    [
        (problem.SHARED, "bell"),
        (
            problem.Layout(offset=True, hierarchical=True, heterogeneity=("alpha0", "alpha_end")),
            "bell",
        ),
        (problem.Layout(offset=True, end_after_loops=False), "dhs"),
    ],
    ids=["shared", "hierarchical+offset, heterogeneous rates", "offset, DHS, whole curve"],
)
def test_structured_curve_derivatives_equal_autodiff_of_the_loss(layout, kinetics):
    """`problem.curve_derivatives` assembles each curve's Hessian from its terms' own few
    variables; it equals jax.value_and_grad and jax.hessian of `curve_loss` to rounding,
    with the rupture terms on and off (stage 1), off the optimum, padding peaks included
    (curves of 3 and 5 peaks in one batch)."""
    start = sb.PolymerParams(
        formation=False, kinetics=kinetics, nu=0.5 if kinetics == "dhs" else 1.0
    )
    curves, peaks, _ = sb.afm.synthetic_sawtooth(
        jax.random.PRNGKey(3), 4, sb.PolymerParams(formation=False), n_bonds=4, noise=10.0
    )
    peaks[1] = peaks[1][2:]  # a curve with fewer peaks: padding in the batch
    batch = problem.pack_curves(
        curves, peaks, speed=1e3, noise=10.0, fit_from=0.0, tail=20.0, spring_in_series=False
    )
    bounds = {n: problem.DEFAULT_BOUNDS[n] for n in problem.global_names(kinetics)}
    pr, log_g = problem.make_problem(batch, layout, start, bounds, max_iter=1, gtol=1e-3)
    log_g = log_g + 0.05 * jnp.arange(1, log_g.shape[0] + 1)
    theta_l = pr.theta_l0 + 0.02
    spread = problem.spread_array(layout, 0.4)
    n_g = log_g.shape[0]
    for nll_weight in (0.0, 1.0):

        def reference(tl, bc):
            def f(th):
                return problem.curve_loss(
                    th[:n_g], th[n_g:], bc, pr.model, nll_weight, spread, layout
                )

            th = jnp.concatenate([log_g, tl])
            return f(th), jax.grad(f)(th), jax.hessian(f)(th)

        def structured(tl, bc):
            return problem.curve_derivatives(log_g, tl, bc, pr.model, nll_weight, spread, layout)

        ref = jax.jit(jax.vmap(reference))(theta_l, batch)
        got = jax.jit(jax.vmap(structured))(theta_l, batch)
        for r, g in zip(ref, got, strict=True):
            assert np.all(np.isfinite(np.asarray(g)))
            np.testing.assert_allclose(g, r, rtol=1e-10, atol=1e-11 * float(jnp.max(jnp.abs(r))))


def test_detachment_likelihood_is_conditioned_on_the_loops_first():
    """One loop (L 60 -> 80 nm), then the end bond, whose rate (α_e = 3/s) makes it break
    first in half the pulls. end_after_loops (the fit's default): exp(-NLL) integrates to 1
    over the region x_loop < x_end, the density of both ruptures given the loop first.
    Without it (the end bond's survival over the whole curve): to P(loop first), which
    4000 stochastic pulls of the same polymer (`sb.pull`) measure independently."""
    p = sb.PolymerParams(formation=False, alpha_end=3.0)
    la, mask = jnp.array([60.0, 80.0]), jnp.ones(2, bool)
    # trapezoids on 150 x 1250 points: on twice as many each way the masses move by 3e-7
    x_loop = np.linspace(0.3, 59.7, 150)

    def mass(end_after_loops):
        def given_loop(a):
            x_end = jnp.linspace(a + 1e-3, 79.8, 1250)
            nll = jax.vmap(
                lambda b: losses.rupture_nll(
                    p, la, jnp.stack([a, b]), mask, 1000.0, end_after_loops=end_after_loops
                )
            )(x_end)
            return jnp.trapezoid(jnp.exp(-nll), x_end)

        return np.trapezoid(np.asarray(jax.jit(jax.vmap(given_loop))(jnp.asarray(x_loop))), x_loop)

    assert mass(True) == pytest.approx(1.0, abs=2e-3)
    n = 4000
    pop = sb.Population(jnp.full((n,), 80.0), jnp.full((n, 1), 20.0))
    ev = np.asarray(
        sb.pull(
            pop, p, 1000.0, 100.0, thresholds="stochastic", key=jax.random.PRNGKey(3)
        ).events.extension
    )
    first = np.mean(np.isfinite(ev[:, 0]) & (ev[:, 0] < ev[:, 1]))
    assert 0.3 < first < 0.6  # the order is far from certain: the test has teeth
    assert mass(False) == pytest.approx(first, abs=4.0 * np.sqrt(first * (1 - first) / n))


@pytest.mark.fit_scale
@pytest.mark.parametrize(
    "alpha0_scale, alpha_end_scale",
    [(None, None), ((0.3, 1.0, 3.0, 10.0), (2.0, 0.5, 1.0, 0.2))],
    ids=["shared rates", "rates per polymer"],
)
def test_bundle_master_equation_matches_stochastic_pull(alpha0_scale, alpha_end_scale):
    """Diffrax mean force of Eqs. (A1.5-A1.6) = mean of 400 stochastic polymers; with
    rate factors per polymer, the master equation's, each polymer with its own rates,
    = the mean of stochastic polymers carrying the same factors."""
    base = sb.sample_population(jax.random.PRNGKey(1), 4, 2)
    base = sb.Population(
        base.contour_length, base.hidden_lengths, alpha0_scale=alpha0_scale,
        alpha_end_scale=alpha_end_scale,
    )  # fmt: skip
    rep = 100
    pop = jax.tree.map(lambda a: jnp.repeat(a, rep, axis=0), base)
    res = sb.pull(pop, TRUE, 1000.0, 300.0, thresholds="stochastic", key=jax.random.PRNGKey(7))
    x = np.linspace(1.0, float(res.extension[-1]), 200)
    f_pull = np.interp(x, np.asarray(res.extension), np.asarray(res.force))
    mean, var = sb.afm.bundle_mean_force(base, TRUE, 1000.0, x)
    mean, sd = rep * np.asarray(mean), np.sqrt(rep * np.asarray(var))
    z = (f_pull - mean) / (sd + 1e-9 * mean.max())
    # Monte Carlo noise only: 5 standard errors at the worst of 200 correlated points
    assert np.max(np.abs(z)) < 5.0
    assert mean.max() > 1e4  # a real signal: several hundred polymers at ~100 pN


def test_bundle_master_equation_takes_each_polymers_own_rates():
    """A population with rate factors: each polymer's state probabilities are those of
    the polymer alone with α0 and α_e times its factors."""
    from sbhl_jax.afm.bundle import bundle_state_probabilities

    base = sb.sample_population(jax.random.PRNGKey(1), 2, 1)
    factors = ((0.5, 2.0), (4.0, 0.25))
    het = sb.Population(
        base.contour_length,
        base.hidden_lengths,
        alpha0_scale=[c0 for c0, _ in factors],
        alpha_end_scale=[ce for _, ce in factors],
    )
    x = np.linspace(1.0, 150.0, 40)
    p = bundle_state_probabilities(het, TRUE, 1000.0, x)
    for i, (c0, ce) in enumerate(factors):
        own = sb.PolymerParams(
            formation=False, alpha0=TRUE.alpha0 * c0, alpha_end=TRUE.alpha_end * ce
        )
        one = jax.tree.map(lambda a, i=i: a[i : i + 1], base)
        np.testing.assert_allclose(
            p[i], bundle_state_probabilities(one, own, 1000.0, x)[0], rtol=1e-9, atol=1e-12
        )
    assert not np.allclose(p[0], p[1], atol=1e-3)  # the factors matter


@pytest.mark.fit_scale
def test_synthetic_recovery_reduced():
    """10 curves at 3 speeds, start 2x off: each error within 3σ of
    the Hessian's, b within 5 %; a curve without peaks is skipped with a warning and counted."""
    curves, peaks, info = sb.afm.synthetic_curves(jax.random.PRNGKey(0), 10, TRUE)
    flat = sb.afm.AFMCurve(extension=np.linspace(1, 100, 200), force=np.zeros(200), name="flat")
    start = sb.PolymerParams(
        formation=False,
        persistence_length=0.2,
        alpha0=0.15,
        dx_break=0.5,
        alpha_end=0.2,
        dx_end=0.075,
    )
    with pytest.warns(UserWarning, match="flat"):
        res = sb.fit_afm(
            curves + [flat], peaks + [np.array([])], start=start, noise=10.0, variant="shared"
        )
    assert res.report["n_skipped"] == 1 and res.report["n_fitted"] == 10
    assert res.report["converged"]
    for n in NAMES:
        err = np.log(float(getattr(res.params, n)) / float(getattr(TRUE, n)))
        assert abs(err) < 3.0 * res.uncertainty[n]["std_log"], (n, err, res.uncertainty[n])
    assert float(res.params.persistence_length) == pytest.approx(0.1, rel=0.05)
    assert res.report["residual_rms_pN"] == pytest.approx(10.0, rel=0.1)


def test_bad_peaks_are_refused_before_work():
    c = sb.afm.AFMCurve(extension=np.linspace(1, 100, 200), force=np.zeros(200), name="c0")
    with pytest.raises(ValueError, match="increasing"):
        sb.fit_afm([c], [np.array([50.0, 40.0])])
    with pytest.raises(ValueError, match="beyond"):
        sb.fit_afm([c], [np.array([150.0])])


def test_arrow_solve_matches_the_dense_solve():
    """The Schur-complement solve of the block-arrow system = a dense solve of (H + λD)δ = -g,
    held variables (masks, padding) fixed at δ = 0."""
    from sbhl_jax.afm.newton import arrow_solve

    rng = np.random.default_rng(0)
    n_g, c, k = 3, 4, 5
    n = n_g + c * k
    m = rng.standard_normal((n, n + 4))
    dense = m @ m.T  # SPD, then cut to the arrow pattern (still SPD: add the diagonal)
    pattern = np.zeros((n, n), bool)
    pattern[:n_g, :] = pattern[:, :n_g] = True
    for i in range(c):
        s = slice(n_g + i * k, n_g + (i + 1) * k)
        pattern[s, s] = True
    dense = np.where(pattern, dense, 0.0) + n * np.eye(n)
    grad = rng.standard_normal(n)
    free_g = np.array([True, False, True])
    free_l = rng.random((c, k)) > 0.3
    lam = 0.7
    h_gl = np.stack([dense[:n_g, n_g + i * k : n_g + (i + 1) * k] for i in range(c)])
    h_ll = np.stack(
        [dense[n_g + i * k : n_g + (i + 1) * k, n_g + i * k : n_g + (i + 1) * k] for i in range(c)]
    )
    d_g, d_l = jnp.asarray(grad[:n_g]), jnp.asarray(grad[n_g:].reshape(c, k))
    step_g, step_l = arrow_solve(
        d_g, d_l, jnp.asarray(dense[:n_g, :n_g]), jnp.asarray(h_gl), jnp.asarray(h_ll),
        jnp.asarray(free_g), jnp.asarray(free_l), lam,
    )  # fmt: skip
    free = np.concatenate([free_g, free_l.ravel()])
    damped = dense + lam * np.diag(np.maximum(np.abs(np.diag(dense)), 1.0))
    ref = np.zeros(n)
    ref[free] = np.linalg.solve(damped[np.ix_(free, free)], -grad[free])
    np.testing.assert_allclose(
        np.concatenate([step_g, np.ravel(step_l)]), ref, rtol=1e-10, atol=1e-12
    )


def _padded_log_lengths(res):
    """log L_k of a fit result, padded as its batch is (padding: any finite value)."""
    k = res.batch.peak_mask.shape[1]
    return jnp.asarray(
        np.stack(
            [np.log(np.pad(a, (0, k - len(a)), constant_values=1.0)) for a in res.available_lengths]
        )
    )


#: The extension grid of `four_curves` (nm): shared, so that fits of those curves share a compilation.
GRID = 0.25 * np.arange(1, 601)


@pytest.fixture(scope="module")
def four_curves():
    """4 model curves (4 loops each, θ ~ Exp(1)) at 1e2, 1e3, 1e4, 1e3 nm/s, 10 pN noise."""
    la = jnp.array(
        [
            [45.0, 60, 75, 95, 115],
            [50, 65, 80, 100, 120],
            [40, 58, 76, 96, 112],
            [48, 62, 82, 98, 118],
        ]
    )
    theta = jax.random.exponential(jax.random.PRNGKey(8), (4, 5))
    speeds = jnp.array([1e2, 1e3, 1e4, 1e3])

    def one(la_c, th, v):
        _, x_star = losses.predicted_ruptures(TRUE, la_c, th[:4], th[4], v)
        return x_star, losses.model_force(jnp.asarray(GRID), la_c, x_star, jnp.ones(5, bool), TRUE)

    x_star, f = jax.jit(jax.vmap(one))(la, theta, speeds)
    f = np.asarray(f) + 10.0 * np.random.default_rng(3).standard_normal(f.shape)
    curves = [
        sb.afm.AFMCurve(extension=GRID, force=f[i], name=f"model-{i}", speed=float(speeds[i]))
        for i in range(4)
    ]
    return curves, [np.asarray(x) for x in x_star]


@pytest.mark.slow
def test_newton_fit_reaches_the_optimum(four_curves):
    """Start 2x off: Newton converges in tens of iterations to a point where an independent
    gradient (jax.grad of the total loss) vanishes in standard-error units, the reduced
    Hessian is positive definite (a minimum), and scipy's L-BFGS-B from the truth ends at
    the same parameters and no lower."""
    from scipy.optimize import minimize

    from sbhl_jax.afm import problem as afm_problem

    curves, peaks = four_curves
    start = sb.PolymerParams(
        formation=False, persistence_length=0.2, alpha0=0.15, dx_break=0.5, alpha_end=0.2, dx_end=0.075
    )  # fmt: skip
    # 4 curves: too few for the curve-clustered sandwich, and said so
    with pytest.warns(UserWarning, match="the ± reported is the Hessian's"):
        res = sb.fit_afm(curves, peaks, start=start, noise=10.0, variant="shared")
    rep = res.report
    assert res.uncertainty_method == "hessian" and rep["variant"] == "shared"
    assert rep["converged"] and rep["method"] == "newton"
    assert rep["iterations"] + rep["iterations_stage1"] < 100
    assert np.all(np.linalg.eigvalsh(res.covariance) > 0.0)

    mask = np.asarray(res.batch.peak_mask)
    model = afm_problem.fit_model(TRUE)

    def unpack(u):
        return u[:5], jnp.zeros(mask.shape).at[mask].set(u[5:])

    vg = jax.jit(jax.value_and_grad(lambda u: afm_problem.total_loss(*unpack(u), res.batch, model)))
    u_fit = np.concatenate(
        [np.log([float(getattr(res.params, n)) for n in NAMES]), np.asarray(_padded_log_lengths(res))[mask]]
    )  # fmt: skip
    value, grad = vg(jnp.asarray(u_fit))
    assert float(value) == pytest.approx(rep["loss"], rel=1e-10)
    diag = np.abs(np.diagonal(res.hessians, axis1=-2, axis2=-1))
    d = np.sqrt(np.maximum(np.concatenate([diag[:, :5].sum(0), diag[:, 5:][mask]]), 1.0))
    assert np.linalg.norm(np.asarray(grad) / d) < 1e-3

    # an independent optimiser from another start: the truth (L_k from the initial guess),
    # variables scaled by sqrt|diag H|
    x0 = np.concatenate(
        [np.log([float(getattr(TRUE, n)) for n in NAMES]),
         np.log(afm_problem.initial_available_lengths(res.batch, TRUE))[mask]]
    )  # fmt: skip

    def fun(u):
        v, g = vg(jnp.asarray(u / d))
        return float(v), np.asarray(g) / d

    ref = minimize(fun, x0 * d, jac=True, method="L-BFGS-B", options={"ftol": 0.0, "gtol": 1e-8})
    assert rep["loss"] <= ref.fun + 1e-8 * abs(ref.fun)
    std = np.sqrt(np.diag(res.covariance))
    np.testing.assert_array_less(np.abs(ref.x[:5] / d[:5] - u_fit[:5]), 0.05 * std)


@pytest.mark.slow
def test_available_lengths_stay_where_the_loss_is_finite(four_curves):
    """The JPK NaN: a first segment that is an adhesion spike at the contact (a dip to -30 pN,
    a spike to +45 pN within 7.5 nm), not a WLC rise. Its force loss is flat as L_1 -> inf
    (the model force -> 0): L-BFGS, with no bound on the L_k, walked out to L_1 = 2e155 nm,
    where the Hessian of the rupture NLL overflowed (its integrand formed k_p from z L / L).
    Now the Hessian is finite there, the L_k are held to z_k in [Z_RUPTURE_MIN, z_reg], and
    the fit, even started far out on the plateau, ends finite inside that box."""
    from sbhl_jax.afm import problem as afm_problem
    from sbhl_jax.afm import solve as afm_solve

    rng = np.random.default_rng(1)
    xr = np.array([7.5, 60.0, 120.0])
    la = np.array([40.0, 75.0, 140.0])
    seg = np.minimum(np.searchsorted(xr, GRID), 2)
    f = np.where(GRID <= xr[-1], np.asarray(sb.wlc_force(GRID, la[seg], TRUE)), 0.0)
    f[GRID <= xr[0]] = 0.0
    f[(GRID > 3.0) & (GRID < 5.5)] = -30.0
    f[(GRID > 6.5) & (GRID <= xr[0])] = 45.0
    f = f + 5.0 * rng.standard_normal(GRID.shape)
    curve = sb.afm.AFMCurve(extension=GRID, force=f, name="adhesion-spike", speed=1000.0)
    # with three model curves beside it, so that the Bell parameters are identifiable
    others, other_peaks = four_curves
    curves, peaks = [curve, *others[1:]], [xr, *other_peaks[1:]]
    batch = afm_problem.pack_curves(
        curves, peaks, speed=500.0, noise=5.0, fit_from=0.0, tail=20.0, spring_in_series=False
    )
    log_g = jnp.log(jnp.array([float(getattr(TRUE, n)) for n in NAMES]))
    model = afm_problem.fit_model(TRUE)
    log_la = jnp.log(jnp.asarray(afm_problem.initial_available_lengths(batch, TRUE)))

    def at(l1):
        return log_la.at[0, :3].set(jnp.log(jnp.array([l1, *la[1:]])))

    fl = [
        float(afm_problem.total_loss(log_g, at(l1), batch, model, 0.0)) for l1 in (1e4, 1e8, 1e150)
    ]
    assert abs(fl[0] - fl[2]) < 0.1 and abs(fl[1] - fl[2]) < 1e-5  # a plateau to infinity
    for l1 in (xr[0] / float(TRUE.z_reg), xr[0] / afm_problem.Z_RUPTURE_MIN, 2.3e155):
        h = afm_solve._hessians_jit(log_g, at(l1), batch, model, jnp.asarray(1.0))
        assert np.all(np.isfinite(np.asarray(h))), l1

    with pytest.warns(UserWarning, match="Hessian"):
        res = sb.fit_afm(curves, peaks, start=TRUE, noise=5.0, variant="shared")
    assert all(np.isfinite(float(getattr(res.params, n))) for n in NAMES)
    assert np.all(np.isfinite(res.covariance))
    z = np.concatenate(
        [p / a for p, a in zip(res.rupture_extensions, res.available_lengths, strict=True)]
    )
    assert np.all(
        (z >= afm_problem.Z_RUPTURE_MIN * (1 - 1e-9)) & (z <= float(TRUE.z_reg) * (1 + 1e-9))
    )

    # the optimiser itself, started out on the plateau (L_1 = 2.3e155 nm): back inside the box
    xk = np.asarray(batch.rupture_extension)
    lo_l = jnp.asarray(np.log(xk / float(TRUE.z_reg)))
    hi_l = jnp.asarray(np.log(xk / afm_problem.Z_RUPTURE_MIN))
    lo = jnp.log(jnp.array([afm_problem.DEFAULT_BOUNDS[n][0] for n in NAMES]))
    hi = jnp.log(jnp.array([afm_problem.DEFAULT_BOUNDS[n][1] for n in NAMES]))
    st = afm_solve._newton_stage(
        log_g, at(2.3e155), lo, hi, lo_l, hi_l, jnp.asarray([True, False, False, False, False]),
        batch.peak_mask, batch, model, jnp.asarray(0.0), jnp.asarray(500), jnp.asarray(1e-3),
    )  # fmt: skip
    assert np.all(np.isfinite(np.asarray(st.theta_l))) and np.isfinite(float(st.theta_g[0]))
    assert np.all(np.asarray(st.theta_l) <= np.asarray(hi_l) + 1e-12)


@pytest.mark.parametrize(
    "curves,says",
    [
        (["x.txt"], "curves[0] is 'x.txt' (a str)"),
        ([1.0], "curves[0] is 1.0 (a float)"),
        ([None], "curves[0] is None (a NoneType)"),
        (np.zeros((2, 3)), "got a NumPy array"),
        ("curves.txt", "got one str"),
    ],
)
def test_items_that_are_not_curves_are_a_type_error_before_any_work(curves, says):
    for call in (sb.fit_afm, sb.afm.prepare_curves):
        with pytest.raises(TypeError, match="sb.load_afm") as err:
            call(curves)
        assert says in str(err.value), str(err.value)


def _model_curves(params, n, seed):
    """n model curves (5 loops each, θ ~ Exp(1)) drawn under `params` at 1e2-1e5 nm/s in
    turn, with 10 pN noise on `GRID`: (curves, rupture extensions)."""
    rng = np.random.default_rng(seed)
    la = rng.uniform(40, 50, (n, 1)) + np.array([0.0, 15, 32, 52, 72]) + rng.uniform(0, 4, (n, 5))
    theta = jax.random.exponential(jax.random.PRNGKey(seed), (n, 5))
    speeds = np.tile([1e2, 1e3, 1e4, 1e5], n // 4 + 1)[:n]

    def one(la_c, th, v):
        _, x_star = losses.predicted_ruptures(params, la_c, th[:4], th[4], v)
        return x_star, losses.model_force(
            jnp.asarray(GRID), la_c, x_star, jnp.ones(5, bool), params
        )

    x_star, f = jax.jit(jax.vmap(one))(jnp.asarray(la), theta, jnp.asarray(speeds))
    f = np.asarray(f) + 10.0 * rng.standard_normal(f.shape)
    curves = [
        sb.afm.AFMCurve(extension=GRID, force=f[i], name=f"dhs-{i}", speed=float(speeds[i]))
        for i in range(n)
    ]
    return curves, [np.asarray(x) for x in x_star]


@pytest.mark.slow
def test_a_dhs_fit_recovers_the_barriers_with_bells_parameters():
    """Curves drawn under the DHS law (ν = 1/2, ΔG = 15 kT for both bonds), fitted from 2x
    off (the barriers from 30 kT): the fit adds the barriers to the globals, holds ν, and
    every global lies within 3 reported σ of the truth (measured: b 0.1 %, ΔG_f 0.5 %)."""
    from sbhl_jax.afm.problem import DHS_NAMES, GLOBAL_NAMES

    truth = sb.PolymerParams(
        formation=False, kinetics="dhs", nu=0.5, barrier_break=15.0, barrier_end=15.0
    )
    curves, peaks = _model_curves(truth, 12, 5)
    start = sb.PolymerParams(
        formation=False, kinetics="dhs", nu=0.5, persistence_length=0.2, alpha0=0.15,
        barrier_break=30.0, barrier_end=30.0,
    )  # fmt: skip
    res = sb.fit_afm(curves, peaks, start=start, noise=10.0, variant="shared")
    rep = res.report
    assert rep["converged"] and res.uncertainty_method == "sandwich"
    assert rep["kinetics"] == {"law": "dhs", "nu": 0.5}
    assert res.params.kinetics == "dhs" and float(res.params.nu) == 0.5
    assert tuple(res.uncertainty) == GLOBAL_NAMES + DHS_NAMES
    assert [row["parameter"] for row in rep["table"]] == list(GLOBAL_NAMES + DHS_NAMES)
    for n in GLOBAL_NAMES + DHS_NAMES:
        err = np.log(float(getattr(res.params, n)) / float(getattr(truth, n)))
        assert abs(err) < 3.0 * res.uncertainty[n]["std_log"], (n, err, res.uncertainty[n])
    assert float(res.params.persistence_length) == pytest.approx(0.1, rel=0.02)
    assert float(res.params.barrier_break) == pytest.approx(15.0, rel=0.1)


def test_a_dhs_start_at_nu_one_and_unknown_bounds_are_refused_before_work():
    c = sb.afm.AFMCurve(extension=np.linspace(1, 100, 200), force=np.zeros(200), name="c0")
    bell_like = sb.PolymerParams(formation=False, kinetics="dhs", nu=1.0)
    with pytest.raises(ValueError, match="nu = 1, which is Bell's law"):
        sb.fit_afm([c], [np.array([50.0])], start=bell_like)
    with pytest.raises(ValueError, match=r"unknown parameters \['barrier'\]"):
        sb.fit_afm([c], [np.array([50.0])], bounds={"barrier": (1.0, 2.0)})
