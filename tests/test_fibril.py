"""Fibril spring law (paper Fig. 3b, SPEC 4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sbhl_jax as sb
from sbhl_jax.chain.fibril import GPA, init_history, spring_stress, update_history


@jax.jit  # one program for every path of the same length
def _scan_law(history, path, p):
    """(history at the end, stress at each strain of `path`), the history updated from
    point to point."""

    def step(h, e):
        e = jnp.atleast_1d(e)
        return update_history(e, h, p), spring_stress(e, h, p)[0]

    return jax.lax.scan(step, history, path)


def drive(strains, p):
    """Follow a strain path step by step, updating the history; return stresses."""
    h, sig = _scan_law(init_history(1), jnp.asarray(strains), p)
    return np.asarray(sig), h


def work_to_failure(p, n=400_001):
    eps = np.linspace(0.0, float(p.failure_strain) * 1.001, n)
    sig, h = drive(eps, p)
    assert bool(h.broken[0])
    return np.trapezoid(sig, eps)


def test_dissipation_ratio_mineralized_over_unmineralized():
    w1 = work_to_failure(sb.FibrilParams(mineralization=1.0))
    w0 = work_to_failure(sb.FibrilParams(mineralization=0.0))
    assert w1 / w0 == pytest.approx(5.0, abs=0.25)
    assert abs(w1 / w0 - 5.0) < 0.01  # the solved failure strain hits it closely


def test_limits_and_magnitudes():
    p1, p0 = sb.FibrilParams(mineralization=1.0), sb.FibrilParams(mineralization=0.0)
    assert p1.modulus == pytest.approx(5.7 * GPA) and p0.modulus == pytest.approx(4.3 * GPA)
    assert 0.5 < p1.failure_strain < 0.6  # SPEC 4: about 0.55
    # peak of the mineralized envelope: sigma_y (1 + h) ~ 0.6 GPa (Buehler 2007)
    assert p1.modulus * p1.yield_strain * (1 + p1.hardening) == pytest.approx(0.6 * GPA, rel=0.01)
    assert p1.stiffness == pytest.approx(2.85e6)  # pN/nm, SPEC 5
    assert p1.yield_force == pytest.approx(3.99e6, rel=1e-3) and p0.yield_force == pytest.approx(
        3.01e6, rel=1e-3
    )
    # ρ A a = 3e-19 kg, and 1 pN·s²/nm = 1e-3 kg; abs=0, since pytest.approx's default
    # absolute tolerance (1e-12) would pass any mass this small
    assert p1.block_mass == pytest.approx(1500 * (100e-9) ** 2 * 20e-9 * 1e3, rel=1e-12, abs=0)
    # the dynamic time scale of SPEC 7: sqrt(m/k) ≈ 1e-11 s
    assert 0.9e-11 < float(np.sqrt(p1.block_mass / p1.stiffness)) < 1.1e-11
    half = sb.FibrilParams(mineralization=0.5)
    assert half.modulus == pytest.approx(5.0 * GPA) and half.hardening == pytest.approx(0.25)


def test_sawtooth_climbs_to_envelope_and_drops():
    p = sb.FibrilParams(mineralization=0.0)
    ey, tooth = p.yield_strain, p.tooth
    eps = jnp.array([ey + 0.5 * tooth, ey + (1 - 1e-9) * tooth, ey + (1 + 1e-9) * tooth])
    sig, _ = drive(eps, p)
    sy = p.modulus * ey
    assert sig[0] == pytest.approx(sy * (1 - p.drop / 2))
    assert sig[1] == pytest.approx(sy, rel=1e-6)
    assert sig[2] == pytest.approx(sy * (1 - p.drop), rel=1e-6)


def test_residual_strain_after_unloading():
    p = sb.FibrilParams(mineralization=1.0)
    e_max = 0.15
    path = np.concatenate([np.linspace(0, e_max, 3001), np.linspace(e_max, 0.0, 3001)])
    sig, h = drive(path, p)
    s_max = sig[3000]
    eps_p = e_max - s_max / p.modulus
    # the unloading branch is the elastic line through (e_max, s_max), zero at eps_p
    unload = path[3001:]
    np.testing.assert_allclose(
        sig[3001:][unload > eps_p], (p.modulus * (unload - eps_p))[unload > eps_p], rtol=1e-9
    )
    assert 0.05 < eps_p < e_max
    # reloading follows the same line back to e_max, then the virgin curve
    s_back = spring_stress(jnp.array([0.5 * (eps_p + e_max)]), h, p)[0]
    assert float(s_back) == pytest.approx(p.modulus * 0.5 * (e_max - eps_p), rel=1e-9)


def test_compression_lost_for_good_after_buckling():
    p = sb.FibrilParams()
    sig, h = drive(np.linspace(0, -0.1, 1001), p)
    assert bool(h.buckled[0])
    assert sig.min() == pytest.approx(-p.modulus * p.yield_strain)
    assert float(spring_stress(jnp.array([-0.01]), h, p)[0]) == 0.0
    assert float(spring_stress(jnp.array([0.01]), h, p)[0]) == pytest.approx(p.modulus * 0.01)


def test_broken_spring_stays_broken():
    p = sb.FibrilParams(mineralization=0.0)
    sig, h = drive(np.linspace(0, 0.25, 5001), p)
    assert bool(h.broken[0])
    for e in (0.3, 0.1, 0.0, -0.05):
        assert float(spring_stress(jnp.array([e]), h, p)[0]) == 0.0


def test_bad_fibril_params():
    with pytest.raises(ValueError, match="mineralization"):
        sb.FibrilParams(mineralization=1.5)
    with pytest.raises(ValueError, match="side"):
        sb.FibrilParams(side=0.0)
    with pytest.raises(ValueError, match="n_blocks"):
        sb.FibrilParams(n_blocks=1)
    with pytest.raises(TypeError, match="unknown"):
        sb.FibrilParams(modulus=3.0)
    # a yield strain at or past the failure strain: named before the failure-strain solve
    order = r"failure_strain_unmineralized \(.*\) must exceed yield_strain"
    for kw in (
        {"yield_strain": 0.2},
        {"yield_strain": 0.3},
        {"failure_strain_unmineralized": 0.05},
    ):
        with pytest.raises(ValueError, match=order):
            sb.FibrilParams(**kw)


def test_closed_form_virgin_work_matches_quadrature():
    from sbhl_jax.chain.fibril import virgin_work

    for phi in (0.0, 0.4, 1.0):
        p = sb.FibrilParams(mineralization=phi)
        for e_end in (0.03, 0.1, 0.137, float(p.failure_strain) * 0.999):
            eps = np.linspace(0.0, e_end, 200_001)
            sig, _ = drive(eps, p)
            assert float(virgin_work(e_end, p)) == pytest.approx(np.trapezoid(sig, eps), rel=2e-5)


def _first_drop(eps0, eps1, history, p, n=40_001):
    """Where a strain path from eps0 to eps1, with the history updated along it, first
    sees the stress fall by more than a tenth of σ_y between neighbouring points: the
    law's jumps, found on the law itself (None: no jump)."""

    path = np.linspace(eps0, eps1, n)
    sig = np.asarray(_scan_law(history, jnp.asarray(path), p)[1])
    falls = np.abs(np.diff(sig)) > 0.1 * float(p.modulus * p.yield_strain)
    falls &= np.abs(sig[1:]) < np.abs(sig[:-1])
    return path[1 + np.argmax(falls)] if falls.any() else None


@pytest.mark.parametrize("max_strain", [0.0, 0.05, 0.085, 0.15, 0.199])
@pytest.mark.parametrize("buckled", [False, True])
def test_law_jumps_are_where_the_law_drops(max_strain, buckled):
    """`law_jumps` names the first slip, failure or buckling a step crosses, and how far
    past it the step ends, as a fine scan of the law along the step finds them: within
    two points of the scan (8e-7 of strain)."""
    from sbhl_jax.chain.fibril import SpringHistory, law_jumps

    p = sb.FibrilParams(mineralization=0.0)
    history = SpringHistory(
        max_strain=jnp.array([max_strain]),
        buckled=jnp.array([buckled]),
        broken=jnp.array([False]),
    )
    eps_p = max_strain - float(spring_stress(jnp.array([max_strain]), history, p)[0]) / p.modulus
    starts = {max_strain, max_strain - 0.01, eps_p - p.yield_strain + 0.003}
    for eps0 in sorted(starts):
        for eps1 in (eps0 + 0.03, eps0 - 0.03, eps0 + 0.001):
            past, travelled = law_jumps(jnp.array([eps0]), jnp.array([eps1]), history, p)
            assert float(travelled[0]) == pytest.approx(abs(eps1 - eps0), rel=1e-12)
            drop = _first_drop(eps0, eps1, history, p)
            expected = 0.0 if drop is None else abs(eps1 - drop)
            assert float(past[0]) == pytest.approx(expected, abs=1.6e-6), (eps0, eps1, drop)
    broken = SpringHistory(history.max_strain, history.buckled, jnp.array([True]))
    assert float(law_jumps(jnp.array([0.0]), jnp.array([0.3]), broken, p)[0][0]) == 0.0
