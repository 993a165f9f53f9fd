"""Curve-level uncertainty (sandwich, bootstrap), model variants, cross-validation,
several pulling speeds in one fit."""

import warnings

import jax
import numpy as np
import pytest

import sbhl_jax as sb
from sbhl_jax.afm import problem as afm_problem
from sbhl_jax.afm import solve as afm_solve

TRUE = sb.PolymerParams(formation=False)
NAMES = afm_problem.GLOBAL_NAMES
TRUTH = np.log([float(getattr(TRUE, n)) for n in NAMES])


def _fit(curves, peaks, **kw):
    """The shared variant unless a test names another: these tests are about the
    uncertainty of the one-b model (the default variant is hierarchical+offset)."""
    kw = {"variant": "shared", **kw}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return sb.fit_afm(curves, peaks, start=TRUE, noise=10.0, **kw)


#: One curve count for the fits below: on one grid they share their compiled programs
#: (the unconverged fit takes the hierarchical fit's 24 curves for the same reason).
N = 16


def _sawtooth(seed, n, **kw):
    kw = {"extent": 260.0, **kw}  # one grid: replicate fits share one compilation
    return sb.afm.synthetic_sawtooth(jax.random.PRNGKey(seed), n, TRUE, **kw)


@pytest.mark.slow
def test_default_intervals_cover_under_correlated_noise_and_model_error():
    """AR(1) noise (ρ = 0.9) and a persistence length per curve (log-normal, spread 0.1),
    fitted with one shared b: over 40 replicate data sets of 16 curves, the default
    (sandwich, curve-clustered) 68 % intervals cover the truth in 55-80 % of the fits,
    pooled over the five parameters, and b's in more than half; the Hessian's, which
    treat every sample as independent, cover b in under a third (experiments/afm_coverage.py
    prints the full table)."""
    hits = {"sandwich": [], "hessian": []}
    ratio = []
    for r in range(40):
        curves, peaks, _ = _sawtooth(
            1000 + r, N, noise=10.0, noise_correlation=0.9, persistence_spread=0.1
        )
        res = _fit(curves, peaks)
        assert res.uncertainty_method == "sandwich"
        err = np.abs(res.theta_g - TRUTH)
        for m in hits:
            hits[m].append(err <= np.sqrt(np.diag(res.covariances[m])))
        ratio.append(np.sqrt(res.covariances["sandwich"][0, 0] / res.covariances["hessian"][0, 0]))
        std = res.uncertainty["persistence_length"]["std_log"]
        assert std == pytest.approx(np.sqrt(res.covariances["sandwich"][0, 0]))
    cover = {m: np.mean(h, axis=0) for m, h in hits.items()}
    assert 0.55 <= cover["sandwich"].mean() <= 0.80, cover
    assert cover["sandwich"][0] > 0.5, cover
    assert cover["hessian"][0] < 1.0 / 3.0, cover
    assert np.median(ratio) > 3.0  # the Hessian's σ(b) is several times too small


@pytest.mark.slow
def test_sandwich_matches_leave_one_curve_out_refits():
    """The default sandwich (CR3: the one-step delete-one-curve jackknife) against exact
    delete-one-curve refits (each curve's weight set to 0 and the fit rerun from the
    optimum), 16 curves. For b, α0, Δx_f the variances agree within 15 %; for the end bond
    (one event per curve, so leaving a curve out moves α_e, Δx_e non-linearly) the exact
    jackknife lies between the uncorrected sandwich (CR1), which is too small, and CR3."""
    n = N
    curves, peaks, _ = _sawtooth(7, n, noise_correlation=0.5, persistence_spread=0.1)
    res = _fit(curves, peaks)
    shifts = []
    for c in range(n):
        w = np.ones(n)
        w[c] = 0.0
        st, *_ = afm_solve.solve(res.problem, res.theta_g, res.theta_l, w, stage1=False)
        shifts.append(np.asarray(st.theta_g) - res.theta_g)
    d = np.asarray(shifts)
    d = d - d.mean(axis=0)
    exact = np.diag(d.T @ d * (n - 1) / n)
    cr3 = np.diag(res.covariances["sandwich"])
    cr1 = np.diag(res.covariances["sandwich_cr1"])
    np.testing.assert_allclose(cr3[:3], exact[:3], rtol=0.15)
    assert np.all((cr1[3:] < exact[3:]) & (exact[3:] < cr3[3:])), (cr1, exact, cr3)


@pytest.mark.slow
def test_bootstrap_over_curves_agrees_with_the_sandwich():
    """100 resamples of whole curves, each refitted warm, none failing: σ of log b, α0, Δx_f
    within a factor 1.5 of the default sandwich's (both estimate the curve-to-curve
    variance; with 100 resamples σ itself is uncertain by ~7 %); for the end bond the
    bootstrap, like exact leave-one-out refits, is below the one-step jackknife (CR3),
    which is conservative there."""
    curves, peaks, _ = _sawtooth(11, N, noise_correlation=0.9, persistence_spread=0.1)
    res = _fit(curves, peaks, uncertainty="bootstrap", n_bootstrap=100, seed=3)
    assert res.uncertainty_method == "bootstrap"
    assert res.report["bootstrap"]["n_not_converged"] == 0
    s_boot = np.sqrt(np.diag(res.covariances["bootstrap"]))
    s_sand = np.sqrt(np.diag(res.covariances["sandwich"]))
    np.testing.assert_array_less(s_boot[:3] / s_sand[:3], 1.5)
    np.testing.assert_array_less(s_sand[:3] / s_boot[:3], 1.5)
    np.testing.assert_array_less(s_boot[3:], s_sand[3:])
    assert res.report["uncertainty_method"] == "bootstrap"
    assert set(res.report["uncertainty_methods_std_log"]) >= {"hessian", "sandwich", "bootstrap"}


@pytest.mark.slow
def test_hierarchical_persistence_length_recovers_the_population():
    """b_c = b exp(s ξ_c), s = 0.25, 24 curves: the hierarchical variant's median b within
    3 of its standard errors of 0.1 nm and its spread within 0.25 ± 0.08 (≈ 3 σ of an
    estimate of s from 24 curves, s/√(2C) = 0.036); each curve's b_c tracks the truth."""
    curves, peaks, info = _sawtooth(21, 24, persistence_spread=0.25)
    res = _fit(curves, peaks, variant="hierarchical")
    err = res.theta_g[0] - np.log(0.1)
    assert abs(err) < 3.0 * res.uncertainty["persistence_length"]["std_log"]
    assert res.spread == pytest.approx(0.25, abs=0.08)
    true_b = info["persistence_lengths"]
    assert np.corrcoef(np.log(res.persistence_lengths), np.log(true_b))[0, 1] > 0.9
    rep = res.report
    assert rep["variant"] == "hierarchical" and rep["n_parameters"] == 5 + rep["n_peaks"] + 25
    # a shared b on the same curves: a worse fit by AIC and BIC
    shared = _fit(curves, peaks)
    assert rep["aic"] < shared.report["aic"] and rep["bic"] < shared.report["bic"]


@pytest.mark.slow
def test_force_offsets_are_recovered_per_curve():
    """A known baseline offset per curve (N(0, 8 pN)) is fitted jointly with the shared
    parameters: the errors in units of their own standard errors (from the block-arrow
    Hessian: each curve's block and the globals' covariance; white noise here, so the
    Hessian's) pass a χ²(16) test at the 1 % level, the fitted offsets correlated with the true ones (r > 0.95); the
    shared-b fit without offsets is worse by AIC and BIC."""
    curves, peaks, _ = _sawtooth(31, N)
    offs = 8.0 * np.random.default_rng(0).standard_normal(N)
    shifted = [
        sb.afm.AFMCurve(extension=c.extension, force=c.force + o, name=c.name, speed=c.speed)
        for c, o in zip(curves, offs, strict=True)
    ]
    res = _fit(shifted, peaks, variant="offset")
    k = res.batch.peak_mask.shape[1]
    free = afm_solve.free_locals(res.problem, res.theta_l)
    se = []
    for c in range(N):  # Var = A⁻¹ + A⁻¹Bᵀ Cov_g B A⁻¹: the globals' uncertainty included
        f = free[c]
        a_inv = np.linalg.inv(res.hessians[c][5:, 5:][np.ix_(f, f)])
        b = res.hessians[c][:5, 5:][:, f]
        var = a_inv + a_inv @ b.T @ res.covariances["hessian"] @ b @ a_inv
        j = int(f[:k].sum())
        se.append(np.sqrt(var[j, j]))
    from scipy import stats

    chi2 = float(np.sum(((res.offsets - offs) / np.asarray(se)) ** 2))
    assert stats.chi2.sf(chi2, N) > 0.01, chi2
    assert np.corrcoef(res.offsets, offs)[0, 1] > 0.95
    plain = _fit(shifted, peaks).report
    assert res.report["aic"] < plain["aic"] and res.report["bic"] < plain["bic"]


@pytest.mark.slow
def test_cross_validated_pit_is_uniform_for_the_true_model_and_not_for_a_wrong_one():
    """5-fold cross-validation over 16 curves drawn from the model: the held-out PIT is
    uniform (KS p > 0.01). The same curves fitted at a pulling speed 10x too low for half of
    them (a model that cannot describe both halves): PIT far from uniform (p < 0.01)."""
    curves, peaks, _ = _sawtooth(41, N, speeds=(1e3,))
    res = _fit(curves, peaks, cv_folds=5)
    cv = res.report["cross_validation"]
    assert cv["folds"] == 5 and cv["n_ruptures"] == sum(len(p) for p in peaks)
    assert cv["ks_pit"][1] > 0.01, cv["ks_pit"]
    wrong = [
        sb.afm.AFMCurve(
            extension=c.extension, force=c.force, name=c.name, speed=c.speed / (10.0 if i % 2 else 1.0)
        )
        for i, c in enumerate(curves)
    ]  # fmt: skip
    bad = _fit(wrong, peaks, cv_folds=5).report["cross_validation"]
    assert bad["ks_pit"][1] < 0.01, bad["ks_pit"]


@pytest.mark.slow
def test_heterogeneous_alpha0_is_recovered_and_passes_the_held_out_check_one_alpha0_fails():
    """α0_c = α0 exp(s ξ_c), s = 1.5 (barrier heterogeneity across molecules), 24 curves at
    three speeds. heterogeneity=("alpha0",): the fitted spread within 25 % of the sample's
    log-sd, the median α0 within 3 σ of the truth, each curve's α0_c tracks its own (r >
    0.8), and the 5-fold held-out PIT (integrated over the fitted population) is uniform
    (KS p > 0.05) and calibrated by tercile of the predicted median force. One α0 for all
    curves on the same data: the held-out check fails at the same 5 % level (seeds 5, 6, 7
    at this size: p = 4e-4, 0.025, 4e-4; with 16 curves, 0.023) with a U-shaped PIT
    histogram (too narrow a predicted spread), and AIC prefers the heterogeneous model
    though it counts every α0_c."""
    n = 24  # the hierarchical fit's curve count: its programs are compiled anyway
    curves, peaks, info = _sawtooth(5, n, alpha0_spread=1.5)
    het = _fit(curves, peaks, heterogeneity=("alpha0",), cv_folds=5)
    rep = het.report
    assert rep["converged"] and rep["heterogeneity"] == ["alpha0"]
    s_sample = float(np.std(np.log(info["alpha0"])))
    assert het.spreads["alpha0"] == pytest.approx(s_sample, rel=0.25)
    assert rep["alpha0_spread_log"] == het.spreads["alpha0"]
    i = NAMES.index("alpha0")
    assert abs(het.theta_g[i] - TRUTH[i]) < 3.0 * het.uncertainty["alpha0"]["std_log"]
    r = np.corrcoef(np.log(het.curve_values["alpha0"]), np.log(info["alpha0"]))[0, 1]
    assert r > 0.8, r
    assert het.curve_params(3).alpha0 == pytest.approx(het.curve_values["alpha0"][3])
    assert rep["n_parameters"] == 5 + rep["n_peaks"] + n + 1
    cv = rep["cross_validation"]
    assert cv["ks_pit"][1] > 0.05, cv["ks_pit"]
    # calibrated: by tercile of the predicted median force, mean PIT 0.5 (± 2.7 SE of 27)
    assert all(abs(r["mean_pit"] - 0.5) < 0.15 for r in cv["misfit"]), cv["misfit"]
    assert sum(cv["pit_histogram"]) == pytest.approx(1.0)
    one = _fit(curves, peaks, cv_folds=5).report
    cv1 = one["cross_validation"]
    assert cv1["ks_pit"][1] < 0.05, cv1["ks_pit"]
    # one α0 predicts too narrow a spread of rupture forces: a U-shaped PIT histogram
    assert cv1["pit_histogram"][0] + cv1["pit_histogram"][-1] > 0.3, cv1["pit_histogram"]
    assert rep["aic"] < one["aic"]


@pytest.mark.slow
def test_every_per_curve_global_has_its_column_spread_and_report_line():
    """hierarchical+offset with both prefactors heterogeneous (named in either order): θ_l
    holds [log L_k, f_c, log b_c, log α0_c, log α_e,c]; `curve_values`, `spreads` and
    `curve_params` follow that order; the report counts every per-curve value and spread
    and writes a line for each."""
    from sbhl_jax.afm.report import report_markdown

    curves, peaks, _ = _sawtooth(7, N, alpha0_spread=0.5)
    res = _fit(curves, peaks, variant="hierarchical+offset", heterogeneity=("alpha_end", "alpha0"))
    order = ("persistence_length", "alpha0", "alpha_end")
    assert res.problem.layout.per_curve == order
    assert tuple(res.curve_values) == order and tuple(res.spreads) == order
    k = res.batch.peak_mask.shape[1]
    np.testing.assert_array_equal(res.offsets, res.theta_l[:, k])
    for j, name in enumerate(order):
        np.testing.assert_array_equal(res.curve_values[name], np.exp(res.theta_l[:, k + 1 + j]))
        assert float(getattr(res.curve_params(2), name)) == res.curve_values[name][2]
    assert res.spread == res.spreads["persistence_length"]
    rep = res.report
    assert rep["heterogeneity"] == ["alpha0", "alpha_end"]
    assert rep["n_parameters"] == 5 + rep["n_peaks"] + N + 3 * (N + 1)
    md = report_markdown(rep)
    assert "heterogeneous alpha0" in md and "heterogeneous alpha_end" in md
    at_bound = rep["per_curve_at_bound"]  # [curve, global] of the per-curve values on a bound
    assert all(c in res.names and g in order for c, g in at_bound)


def test_the_variant_table_names_the_heterogeneity_of_its_rows():
    from sbhl_jax.afm.report import variant_table_markdown

    row = {"variant": "shared", "rms_pN": 8.0, "ratio": 1.2, "n_parameters": 9}
    md = variant_table_markdown(
        [{**row, "heterogeneity": ["alpha0"], "aic": 10.0, "bic": 12.0}, {**row, "aic": None}]
    )
    assert "| shared, heterogeneous alpha0 | 8.00 | 1.200 | 9 |" in md
    assert "| shared | 8.00 | 1 | 9 | - |" in md


def test_the_held_out_pit_over_a_log_normal_prefactor_is_the_integral():
    """`events.mixture_pit`: 1 - E[exp(-H e^(sξ))] against adaptive quadrature (1e-12), and
    1 - exp(-H) at s = 0."""
    from scipy import integrate, stats

    from sbhl_jax.afm.events import mixture_pit

    for h in (1e-6, 1e-3, 0.3, 1.0, 4.0, 30.0, 1e3):
        assert mixture_pit(h, 0.0) == pytest.approx(1.0 - np.exp(-h), abs=1e-14)
        for s in (0.05, 0.2, 1.0, 2.5, 4.0):
            exact = (
                1.0
                - integrate.quad(
                    lambda x: np.exp(-h * np.exp(s * x)) * stats.norm.pdf(x),
                    -12,
                    12,
                    epsabs=1e-14,
                    limit=200,
                )[0]
            )
            assert mixture_pit(h, s) == pytest.approx(exact, abs=1e-12), (h, s)


@pytest.mark.parametrize(
    "heterogeneity, method, message",
    [
        (("dx_break",), "newton", "heterogeneity names rate prefactors.*got 'dx_break'"),
        (("alpha0", "alpha0"), "newton", "names a parameter twice"),
        (("alpha0",), "lbfgs", "needs method='newton'"),
    ],
)
def test_bad_heterogeneity_is_named_before_any_work(heterogeneity, method, message):
    curves, peaks, _ = _sawtooth(5, 2)
    with pytest.raises(ValueError, match=message):
        sb.fit_afm(curves, peaks, variant="shared", method=method, heterogeneity=heterogeneity)


def _speed_fits(n_curves, seed=51):
    kw = {"n_bonds": 8, "noise": 10.0}
    one, p_one, _ = _sawtooth(seed, n_curves, speeds=(1e3,), **kw)
    three, p_three, _ = _sawtooth(seed, n_curves, speeds=(1e2, 1e3, 1e4), **kw)
    return _fit(one, p_one), _fit(three, p_three)


@pytest.mark.slow
def test_several_speeds_separate_rate_and_distance_reduced():
    """40 curves of 8 loops, each curve fitted at its own speed. At one speed (10³ nm/s) the
    sacrificial bond's rate and distance are identified only together (|corr| > 0.95,
    said in the report's notes); at 10², 10³, 10⁴ nm/s the correlation falls below 0.95,
    σ(log α0) and σ(log Δx_f) shrink by more than 1.5x, and both errors lie within
    3 σ of the truth. (The 10 % target needs ~10x the curves: the slow test below.)"""
    r1, r3 = _speed_fits(40)
    assert abs(r1.report["bell_correlation"]["alpha0/dx_break"]) > 0.95
    assert any(n.startswith("alpha0/dx_break") for n in r1.report["notes"])
    assert abs(r3.report["bell_correlation"]["alpha0/dx_break"]) < 0.95
    s1 = np.sqrt(np.diag(r1.covariances["sandwich"]))[1:3]
    s3 = np.sqrt(np.diag(r3.covariances["sandwich"]))[1:3]
    np.testing.assert_array_less(1.5 * s3, s1)
    np.testing.assert_array_less(np.abs(r3.theta_g - TRUTH)[1:3], 3.0 * s3)
    assert r3.report["speed_nm_per_s"] == [1e2, 1e3, 1e4]


@pytest.mark.fit_scale
def test_several_speeds_recover_rate_and_distance_within_10_percent():
    """400 curves of 8 loops (3600 ruptures). At 10², 10³, 10⁴ nm/s: α0 and Δx_f each within
    10 % of the truth, with σ(log) < 0.05 (10 % is > 2 σ: by design, not by luck). At one
    speed, with as many curves: σ(log α0) > 0.05, i.e. 10 % cannot be promised, and
    |corr(α0, Δx_f)| > 0.95."""
    r1, r3 = _speed_fits(400)
    err3 = np.abs(np.exp(r3.theta_g[1:3] - TRUTH[1:3]) - 1.0)
    assert err3.max() < 0.10, err3
    np.testing.assert_array_less(np.sqrt(np.diag(r3.covariances["sandwich"]))[1:3], 0.05)
    assert np.sqrt(r1.covariances["sandwich"][1, 1]) > 0.05
    assert abs(r1.report["bell_correlation"]["alpha0/dx_break"]) > 0.95


@pytest.mark.fit_scale
def test_end_bond_is_recovered_within_10_percent_given_the_loops_first():
    """2000 curves of 8 loops at 10², 10³, 10⁴ nm/s, drawn with every loop before the
    detachment (redrawn otherwise, as curves are selected). The default likelihood counts
    the end bond's survival from the last loop on: α_e and Δx_e within 10 % of the truth,
    and within 2.5 σ. Its survival over the whole curve instead pulls α_e low by over
    25 % (more than 4 σ) on the same curves: the bias that conditioning removes."""
    curves, peaks, _ = _sawtooth(51, 2000, speeds=(1e2, 1e3, 1e4), n_bonds=8)
    for end_bond in ("after_loops", "whole_curve"):
        res = _fit(curves, peaks, end_bond=end_bond)
        err = np.exp(res.theta_g[3:5] - TRUTH[3:5]) - 1.0
        sigma = np.sqrt(np.diag(res.covariances["sandwich"]))[3:5]
        if end_bond == "after_loops":
            assert np.abs(err).max() < 0.10, err
            np.testing.assert_array_less(np.abs(res.theta_g[3:5] - TRUTH[3:5]), 2.5 * sigma)
        else:
            assert err[0] < -0.25 and TRUTH[3] - res.theta_g[3] > 4.0 * sigma[0], (err, sigma)


@pytest.mark.slow
def test_unconverged_fit_has_no_uncertainty_by_any_method():
    """max_iter=0: every covariance (Hessian, sandwich, bootstrap) is NaN and unavailable,
    the report's ± and σ are null (strict JSON) and "n/a" in its markdown; the bootstrap
    and the cross-validation, refits from that point, are skipped and noted; the progress
    messages say each stage (the spread's EM too) with its loss and gradient norm."""
    import json

    from sbhl_jax.afm.report import report_markdown

    curves, peaks, _ = _sawtooth(5, 24)  # the hierarchical fit's size
    said = []
    res = _fit(
        curves,
        peaks,
        max_iter=0,
        variant="hierarchical",
        uncertainty="bootstrap",
        n_bootstrap=5,
        cv_folds=2,
        progress=said.append,
    )
    rep = res.report
    assert rep["converged"] is False and rep["uncertainty_available"] is False
    assert {"hessian", "sandwich", "bootstrap"} <= set(res.covariances)
    assert all(np.isnan(c).all() for c in res.covariances.values())
    assert np.isnan(res.covariance).all()
    assert all(not u["available"] and np.isnan(u["std_log"]) for u in res.uncertainty.values())
    assert all(row["plus_minus"] is None and row["std_log10"] is None for row in rep["table"])
    assert all(v is None for m in rep["uncertainty_methods_std_log"].values() for v in m.values())
    assert "bootstrap" not in rep and "cross_validation" not in rep
    assert any("bootstrap skipped" in n for n in rep["notes"])
    assert any("cross-validation skipped" in n for n in rep["notes"])
    json.dumps(rep, allow_nan=False)
    md = report_markdown(rep)
    assert "not converged" in md and "| n/a |" in md
    text = "\n".join(said)
    for what in ("stage 1 (b and the L_k, b_c", "stage 2 (all parameters", "spread EM update 1"):
        assert what in text, text
    assert "loss" in text and "|scaled gradient|" in text and "report: residuals" in text
    assert "bootstrap skipped" in text
