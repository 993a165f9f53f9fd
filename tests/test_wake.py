"""How the crack grows (`crack_metrics`' speed profile, window speed, wake ratio and
linearity flag; study/wake.py) on histories with known profiles, and bad windows."""

import types

import jax
import numpy as np
import pytest

import sbhl_jax as sb

A = 20.0  # nm, block length
V0 = 1000.0  # nm/s
EA = 5.7e3 * 1e4  # pN: 5.7 GPa over a 100 nm square


def history(arrival, force=None, n_rows=400):
    """A result whose blocks detach at `arrival` [n] (s), one block of `A` nm each, with
    the interface force `force(t)` (pN; default constant) on `n_rows` output rows."""
    arrival = np.asarray(arrival, float)
    n = len(arrival)
    t = np.linspace(0.0, 1.2 * arrival[-1], n_rows)
    crack = A * np.searchsorted(arrival, t, side="right")
    f = np.full_like(t, 1e6) if force is None else force(t)
    return types.SimpleNamespace(
        time=t,
        crack_length=crack,
        interface_force=f,
        f_avg=f / (A * n),
        edge_displacement=V0 * t,
        n_attached=np.where(crack >= A * n, 0, 5),
        n_outputs=n_rows,
        energy={"dissipated": np.linspace(0.0, 10.0, n_rows)},
        instability_time=np.nan,
        block_detach_time=arrival,
        block_length=A,
    )


def config():
    return sb.ChainConfig(loading=sb.LoadingParams(speed=V0))


def ea_of(cfg):
    return float(cfg.fibril.modulus) * float(cfg.fibril.area)


C = A * np.arange(1, 51)  # crack lengths at the 50 arrivals, nm


def test_a_linear_history_is_recovered_and_flagged_linear():
    cfg = config()
    f0 = 2e6  # pN
    v = V0 * ea_of(cfg) / f0  # the wake-controlled speed: a wake ratio of 1
    m = sb.crack_metrics(history(0.01 + C / v, lambda t: np.full_like(t, f0)), config=cfg)
    c, local = m["speed_profile"]
    np.testing.assert_allclose(c, C)
    np.testing.assert_allclose(local, v, rtol=1e-9)
    assert m["window_speed"] == pytest.approx(v, rel=1e-9)
    assert m["initiation_force"] == pytest.approx(f0, rel=1e-12)
    assert m["wake_speed"] == pytest.approx(v, rel=1e-12)
    assert m["wake_ratio"] == pytest.approx(1.0, rel=1e-9)
    assert m["stable_acceleration"] == pytest.approx(1.0, rel=1e-9)
    assert m["stable_linear"] is True
    assert m["reasons"] == {}


def test_an_exponentially_accelerating_history_is_recovered_and_flagged():
    """v(c) = v0 exp(c/λ), λ = 240 nm (the e-folding length at paper scale): arrival
    t(c) = λ/v0 (1 - exp(-c/λ)). The two-segment fit still reports a stable speed; the
    flag says it is not one."""
    v0, lam = 3e4, 240.0
    m = sb.crack_metrics(history(0.1 + lam / v0 * (1 - np.exp(-C / lam))))
    c, local = m["speed_profile"]
    interior = (c > 60) & (c < C[-1] - 60)  # full ±50 nm windows
    # the least squares over ±50 nm of an exponential: within 1 % of its value (measured 0.4 %)
    np.testing.assert_allclose(local[interior], v0 * np.exp(c[interior] / lam), rtol=0.01)
    # the window 20-200 nm: the speed near its middle, within its curvature
    assert v0 * np.exp(20 / lam) < m["window_speed"] < v0 * np.exp(200 / lam)
    assert np.isfinite(m["stable_speed"])
    assert m["stable_acceleration"] > 2.0 and m["stable_linear"] is False


def test_a_linear_regime_then_a_runaway_is_linear_up_to_its_breakpoint():
    v1, c_b = 2e4, 300.0
    t = np.where(C <= c_b, C / v1, c_b / v1 + (C - c_b) / (10 * v1))
    m = sb.crack_metrics(history(0.05 + t))
    assert m["critical_length"] == pytest.approx(c_b)
    assert m["stable_speed"] == pytest.approx(v1, rel=1e-6)
    assert m["window_speed"] == pytest.approx(v1, rel=1e-9)
    assert m["stable_acceleration"] == pytest.approx(1.0, rel=1e-6)
    assert m["stable_linear"] is True
    c, local = m["speed_profile"]
    np.testing.assert_allclose(local[c <= c_b - 50], v1, rtol=1e-9)
    np.testing.assert_allclose(local[c >= c_b + 50], 10 * v1, rtol=1e-9)


def test_the_wake_stretch_peaks_where_force_times_length_does():
    """F falling linearly from F0 to 0 over the history: F(c)·c peaks at half the length."""
    arrival = 0.01 + C / 2e4
    t_end = 1.2 * arrival[-1]
    f0 = 3e6
    # F(t) such that at each arrival F = F0 (1 - c / (2 c_mid)), c_mid = 500 nm
    force = lambda t: f0 * (1 - np.interp(t, arrival, C) / 1000.0)  # noqa: E731
    cfg = config()
    m = sb.crack_metrics(history(arrival, force, n_rows=4000), config=cfg)
    assert t_end > arrival[-1]
    assert m["critical_length_wake"] == pytest.approx(500.0)
    assert m["wake_stretch_max"] == pytest.approx(f0 * 0.5 * 500.0 / ea_of(cfg), rel=1e-3)


def test_without_the_config_the_wake_ratio_is_nan_with_a_reason():
    m = sb.crack_metrics(history(0.01 + C / 2e4))
    assert np.isnan(m["wake_ratio"]) and np.isnan(m["wake_stretch_max"])
    assert np.isnan(m["wake_speed"]) and "config=" in m["reasons"]["wake_speed"]
    assert "config=" in m["reasons"]["wake_ratio"]
    assert np.isfinite(m["window_speed"]) and np.isfinite(m["critical_length_wake"])


def test_a_window_outside_the_crack_or_empty_is_nan_with_a_reason():
    res = history(0.01 + C[:8] / 2e4)  # the crack reaches 160 nm
    m = sb.crack_metrics(res, config=config())
    assert np.isnan(m["window_speed"]) and np.isnan(m["wake_ratio"])
    assert "reached 160 nm, short of the window's end" in m["reasons"]["window_speed"]
    assert "no window speed" in m["reasons"]["wake_ratio"]
    m = sb.crack_metrics(res, speed_window=(41.0, 59.0))  # between two blocks
    assert np.isnan(m["window_speed"])
    assert "0 blocks arrived within the window (41, 59) nm" in m["reasons"]["window_speed"]
    assert sb.crack_metrics(res, speed_window=(20.0, 100.0))["window_speed"] == pytest.approx(2e4)


@pytest.mark.parametrize(
    "window, message",
    [
        ((200.0, 20.0), "bounds reversed or equal: low 200.0 nm, high 20.0 nm"),
        ((50.0, 50.0), "bounds reversed or equal"),
        ((-1.0, 50.0), "finite and >= 0"),
        ((np.nan, 50.0), "finite and >= 0"),
        ((20.0,), r"must be \(low, high\)"),
    ],
)
def test_a_bad_window_is_refused_naming_its_bounds(window, message):
    with pytest.raises(ValueError, match=message):
        sb.crack_metrics(history(0.01 + C / 2e4), speed_window=window)


def test_a_bad_profile_width_is_refused():
    with pytest.raises(ValueError, match="profile_half_width"):
        sb.crack_metrics(history(0.01 + C / 2e4), profile_half_width=0.0)


def wake_paced_config(modulus_factor=1.0, density_factor=1.0):
    """50 blocks of 20 nm whose fibril is 40x more compliant than the paper's and elastic
    to 50 % strain, at D = 2.5/nm: the load-transfer length sqrt(2·EA·slip/f) is well
    inside the chain, as the paper's is inside a fibril of several µm. Quasistatic, to
    t = 0.2 s: the crack past the window (240-1000 nm), and each variant's run ended
    before its crack runs away (the softer and the denser chain's cracks accelerate after
    300 nm; quasistatic steps resolve such a crack one rupture at a time, in steps of
    1e-7 to 1e-6 s)."""
    e = 0.025 * modulus_factor
    return sb.ChainConfig(
        fibril=sb.FibrilParams(
            n_blocks=50,
            length=1000.0,
            modulus_mineralized=5.7e3 * e,
            modulus_unmineralized=4.3e3 * e,
            yield_strain=0.5,
            failure_strain_unmineralized=1.0,
        ),
        population=sb.PopulationParams(density=2.5 * density_factor, n_bonds=2),
        loading=sb.LoadingParams(duration=0.2),
        dynamic=sb.DynamicParams(mode="quasistatic"),
    )


@pytest.mark.slow
def test_the_window_speed_follows_the_wake_controlled_speed():
    """Halving the modulus or doubling the density changes the window speed as it changes
    V0·EA/F_init, within 15 % (measured: 5 % and 1 %)."""
    key = jax.random.PRNGKey(0)

    def speeds(cfg):
        m = sb.crack_metrics(sb.simulate(cfg, key), config=cfg)  # each run ends successfully
        assert m["reasons"] == {}, m["reasons"]
        return m["window_speed"], cfg.loading.speed * ea_of(cfg) / m["initiation_force"]

    v, v_wake = speeds(wake_paced_config())
    for cfg in (wake_paced_config(modulus_factor=0.5), wake_paced_config(density_factor=2.0)):
        v2, v_wake2 = speeds(cfg)
        assert v2 / v == pytest.approx(v_wake2 / v_wake, rel=0.15)


def test_the_report_says_where_a_regime_accelerates_or_the_wake_does_not_pace():
    from sbhl_jax.study.rundir import growth_notes

    paced = {"stable_linear": True, "stable_acceleration": 1.1, "wake_ratio": 0.95}
    assert growth_notes(paced) == []
    notes = growth_notes({"stable_linear": False, "stable_acceleration": 2.8, "wake_ratio": 0.3})
    assert len(notes) == 2
    assert "not linear: its speed grows 2.8x" in notes[0] and "window_speed" in notes[0]
    assert "wake ratio 0.3 < 0.5" in notes[1]
    unknown = {"stable_linear": None, "stable_acceleration": None, "wake_ratio": None}
    assert growth_notes(unknown) == []
