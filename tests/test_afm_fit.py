"""AFM fitting: rate integrals, implicit rupture gradients, rupture likelihood, bundle mean, recovery."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad

import sbhl_jax as sb
from sbhl_jax.afm import losses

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


def test_force_curve_loss_gradient_matches_finite_differences(one_curve):
    """Item 3a: ruptures by implicit differentiation of I(x*; θ) = θ_s, smooth weights τ."""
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
    """Item 3b: the Bell first-passage likelihood is differentiable in rates and distances."""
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


@pytest.mark.slow
def test_bundle_master_equation_matches_stochastic_pull():
    """Item 3c: diffrax mean force of Eqs. (A1.5-A1.6) = mean of 400 stochastic polymers."""
    base = sb.sample_population(jax.random.PRNGKey(1), 4, 2)
    rep = 100
    pop = sb.Population(
        jnp.repeat(base.contour_length, rep), jnp.repeat(base.hidden_lengths, rep, axis=0)
    )
    res = sb.pull(pop, TRUE, 1000.0, 300.0, thresholds="stochastic", key=jax.random.PRNGKey(7))
    x = np.linspace(1.0, float(res.extension[-1]), 200)
    f_pull = np.interp(x, np.asarray(res.extension), np.asarray(res.force))
    mean, var = sb.afm.bundle_mean_force(base, TRUE, 1000.0, x)
    mean, sd = rep * np.asarray(mean), np.sqrt(rep * np.asarray(var))
    z = (f_pull - mean) / (sd + 1e-9 * mean.max())
    # Monte Carlo noise only: 5 standard errors at the worst of 200 correlated points
    assert np.max(np.abs(z)) < 5.0
    assert mean.max() > 1e4  # a real signal: several hundred polymers at ~100 pN


@pytest.mark.slow
def test_synthetic_recovery_reduced():
    """Item 5 at reduced size: 10 curves at 3 speeds, start 2x off: each error within 3σ of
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
        res = sb.fit_afm(curves + [flat], peaks + [np.array([])], start=start, noise=10.0)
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
