"""AFM loaders, preprocessing and the per-peak WLC fit (sbhl_jax/afm)."""

import re

import numpy as np
import pytest

import sbhl_jax as sb
from sbhl_jax.afm import load_csv, load_fodis, load_jpk, save_csv

KT = 4.114  # pN·nm


# ---------------------------------------------------------------- synthetic files


def _write_fodis(path, curves):
    """curves: list of (separation nm, force pN); shorter ones NaN-padded, in m and N."""
    n = max(len(x) for x, _ in curves)
    cols = []
    for x, f in curves:
        pad = np.full(n - len(x), np.nan)
        cols += [np.concatenate([f * 1e-12, pad]), np.concatenate([x * 1e-9, pad])]
    np.savetxt(path, np.column_stack(cols), fmt="%.17g")


JPK_HEADER = """# TEXT EXPORT
# force-settings.type: relative-force-settings
# force-settings.retract-scan-time: {t_retract}
# force-settings.relative-z-start: {z_start}
#
"""

JPK_SEGMENT = """# segmentIndex: {index}
# segment: {name}
# columns: tipSampleSeparation vDeflection height time
# springConstant: {k}
# units: m N m s
#
"""


def _write_jpk(path, segments, t_retract=2.0, z_start=1.0e-6, k=0.0976):
    """segments: list of (name, separation nm, pulling force pN); written JPK-style, pull < 0."""
    text = JPK_HEADER.format(t_retract=t_retract, z_start=z_start)
    for i, (name, x, f) in enumerate(segments):
        text += JPK_SEGMENT.format(index=i, name=name, k=k)
        t = np.arange(len(x)) * 1e-3
        rows = np.column_stack([x * 1e-9, -f * 1e-12, 1e-5 + x * 1e-9, t])
        text += "\n".join(" ".join(f"{v:.17g}" for v in r) for r in rows) + "\n\n"
    path.write_text(text)


def _curve(n, seed):
    rng = np.random.default_rng(seed)
    x = np.linspace(-5.0, 300.0, n)
    return x, 50.0 * np.sin(x / 20.0) + rng.normal(0.0, 5.0, n)


def test_fodis_round_trip_units_and_padding(tmp_path):
    (x0, f0), (x1, f1) = _curve(50, 0), _curve(37, 1)
    path = tmp_path / "two.txt"
    _write_fodis(path, [(x0, f0), (x1, f1)])
    curves = load_fodis(path)
    assert [len(c) for c in curves] == [50, 37]  # NaN padding dropped
    np.testing.assert_allclose(curves[0].extension, x0, rtol=1e-14)
    np.testing.assert_allclose(curves[1].force, f1, rtol=1e-14)  # pN, sign kept
    assert curves[1].metadata["padding_rows"] == 13
    assert [c.name for c in sb.load_afm(path)] == ["two#0", "two#1"]


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda rows: rows.__setitem__(2, rows[2].replace(rows[2].split()[1], "1.2.3")),
            ":3: not a number",
        ),
        (lambda rows: rows.__setitem__(1, rows[1] + " 7.0 8.0"), ":2: 6 columns"),
        (lambda rows: rows.__setitem__(slice(None), [r + " 1.0" for r in rows]), ":1: 5 col"),
    ],
)
def test_fodis_malformed_names_file_and_line(tmp_path, edit, message):
    path = tmp_path / "bad.txt"
    _write_fodis(path, [_curve(6, 0), _curve(6, 1)])
    rows = path.read_text().splitlines()
    edit(rows)
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*" + message):
        load_fodis(path)


def test_fodis_hole_inside_a_curve_is_an_error(tmp_path):
    x, f = _curve(8, 0)
    f[3] = np.nan
    path = tmp_path / "hole.txt"
    _write_fodis(path, [(x, f)])
    with pytest.raises(ValueError, match="curve 0.*data row 4"):
        load_fodis(path)


def test_jpk_round_trip_retract_sign_and_metadata(tmp_path):
    x_ext, f_ext = _curve(20, 0)
    x_ret, f_ret = _curve(64, 1)
    path = tmp_path / "jpk-force-save-0001.txt"
    _write_jpk(
        path,
        [
            ("extend", x_ext[::-1], f_ext),
            ("pause", x_ext[:5], f_ext[:5]),
            ("retract", x_ret, f_ret),
        ],
        t_retract=0.5,
        z_start=2.0e-6,
        k=0.05,
    )
    curve = load_jpk(path)
    np.testing.assert_allclose(curve.extension, x_ret, rtol=1e-14)
    np.testing.assert_allclose(curve.force, f_ret, rtol=1e-14)  # flipped back: tension > 0
    assert curve.speed == pytest.approx(2.0e-6 * 1e9 / 0.5)  # nm/s
    assert curve.spring_constant == pytest.approx(50.0)  # 0.05 N/m = 50 pN/nm
    assert curve.metadata["segments"] == ["extend", "pause", "retract"]
    assert curve.metadata["segment_points"] == [20, 5, 64]
    # the synthetic height column rises 305 nm over 63 ms of segment time
    assert curve.metadata["speed_measured_nm_per_s"] == pytest.approx(305.0 / 0.063, rel=1e-9)
    assert sb.load_afm(path)[0].name == "jpk-force-save-0001"
    text = path.read_text().replace("# force-settings.relative-z-start: 2e-06\n", "")
    path.write_text(text)
    assert load_jpk(path).speed == pytest.approx(305.0 / 0.063, rel=1e-9)  # no header speed


def test_jpk_malformed_and_missing_retract(tmp_path):
    x, f = _curve(10, 0)
    path = tmp_path / "j.txt"
    _write_jpk(path, [("extend", x, f)])
    with pytest.raises(ValueError, match=re.escape(str(path)) + r":\d+: no retract segment"):
        load_jpk(path)
    _write_jpk(path, [("extend", x, f), ("retract", x, f)])
    lines = path.read_text().splitlines()
    last = max(i for i, line in enumerate(lines) if line and not line.startswith("#"))
    lines[last] = lines[last].replace(lines[last].split()[1], "abc")
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}:{last + 1}: not a number: 'abc'")):
        load_jpk(path)
    lines[last] = "1.0 2.0"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=f":{last + 1}: 2 columns"):
        load_jpk(path)


def test_csv_round_trip_and_errors(tmp_path):
    x, f = _curve(30, 2)
    curve = sb.AFMCurve(x, f, name="c", speed=123.0, spring_constant=40.0)
    path = save_csv(curve, tmp_path / "c.csv")
    back = sb.load_afm(path)[0]
    np.testing.assert_array_equal(back.extension, x)  # 17 digits: bit exact
    np.testing.assert_array_equal(back.force, f)
    assert (back.name, back.speed, back.spring_constant) == ("c", 123.0, 40.0)
    lines = path.read_text().splitlines()
    lines[6] = "1.0,x"
    path.write_text("\n".join(lines))
    with pytest.raises(ValueError, match=re.escape(f"{path}:7: not a number: 'x'")):
        load_csv(path)
    path.write_text("x,force\n1,2\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}:1: header") + ".*extension_nm"):
        load_csv(path)


def test_load_afm_directory_list_and_missing_extra(tmp_path, monkeypatch):
    _write_fodis(tmp_path / "a.txt", [_curve(10, 0), _curve(10, 1)])
    x, f = _curve(12, 3)
    _write_jpk(tmp_path / "b.txt", [("extend", x, f), ("retract", x, f)])
    save_csv(sb.AFMCurve(*_curve(12, 4), name="c"), tmp_path / "c.csv")  # another measurement
    (tmp_path / "README.md").write_text("not a curve")
    (tmp_path / "plot.png").write_bytes(b"\x89PNG")
    curves = sb.load_afm(tmp_path)
    assert [c.name for c in curves] == ["a#0", "a#1", "b", "c"]
    assert len(sb.load_afm([tmp_path / "b.txt", tmp_path / "c.csv"])) == 2
    monkeypatch.setitem(__import__("sys").modules, "afmformats", None)  # not installed
    (tmp_path / "d.ibw").write_bytes(b"\x00")
    with pytest.raises(ImportError, match=r"sbhl-jax\[afm\]"):
        sb.load_afm(tmp_path / "d.ibw")
    # .jpk-force files are read natively (no afmformats): a broken one is a ValueError
    (tmp_path / "e.jpk-force").write_bytes(b"\x00")
    with pytest.raises(ValueError, match="e.jpk-force: not a .jpk-force archive"):
        sb.load_afm(tmp_path / "e.jpk-force")
    with pytest.raises(FileNotFoundError, match="nope"):
        sb.load_afm(tmp_path / "nope.txt")


def test_afmformats_tab_round_trip(tmp_path):
    """A vendor-neutral afmformats .tab file (approach + retract) through load_afm."""
    afmformats = pytest.importorskip("afmformats", reason="optional extra 'afm' not installed")
    from afmformats.mod_force_distance import AFMForceDistance

    n = 40
    x = np.r_[np.linspace(300.0, 0.0, n // 2), np.linspace(0.0, 300.0, n // 2)]  # nm
    f = np.r_[np.zeros(n // 2), np.linspace(0.0, 100.0, n // 2)]  # pN, tension
    data = {
        "force": -f * 1e-12,  # afmformats: N, compressive positive
        "segment": np.r_[np.zeros(n // 2), np.ones(n // 2)].astype(np.uint8),
        "tip position": x * 1e-9,
        "height (measured)": x * 1e-9,
        "time": np.arange(n) * 1e-3,
    }
    meta = {
        "spring constant": 0.05,
        "speed retract": 5e-7,
        "speed approach": 5e-7,
        "imaging mode": "force-distance",
        "path": str(tmp_path / "a.tab"),
        "enum": 0,
        "sensitivity": 1e-8,
        "duration": 1.0,
        "point count": n,
    }
    AFMForceDistance(data, meta).export_data(tmp_path / "a.tab", fmt="tab")
    assert afmformats.__name__ == "afmformats"
    (curve,) = sb.load_afm(tmp_path / "a.tab")
    np.testing.assert_allclose(curve.extension, x[n // 2 :], rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(curve.force, f[n // 2 :], rtol=1e-7, atol=1e-6)
    assert curve.speed == pytest.approx(500.0) and curve.spring_constant == pytest.approx(50.0)
    # without a tip position (JPK binaries): separation = height + F/k
    del data["tip position"]
    AFMForceDistance(data, meta).export_data(tmp_path / "b.tab", fmt="tab")
    (curve,) = sb.load_afm(tmp_path / "b.tab")
    x_tip = x[n // 2 :] - f[n // 2 :] / 50.0  # nm: pulling bends the tip towards the surface
    np.testing.assert_allclose(curve.extension, x_tip, rtol=1e-7, atol=1e-6)


# ---------------------------------------------------------------- real files


def test_real_cnga1_curves(afm_dir):
    curves = sb.load_afm(afm_dir / "fodis" / "CNGA1_104_selected.txt")
    assert len(curves) == 104
    assert all(len(c) == 1431 for c in curves)
    x = np.concatenate([c.extension for c in curves])
    f = np.concatenate([c.force for c in curves])
    assert np.isfinite(x).all() and np.isfinite(f).all()
    # the README's ranges: separation about -28 to 360 nm, force -385 to +367 pN
    assert -30.0 < x.min() < -25.0 and 355.0 < x.max() < 365.0
    assert -390.0 < f.min() < -380.0 and 360.0 < f.max() < 370.0


def test_real_jpk_retract_segment(afm_dir):
    path = afm_dir / "fodis" / "jpk-force-save-0441.txt"
    curve = sb.load_afm(path)[0]
    assert len(curve) == 4096 and curve.metadata["segments"] == ["extend", "pause", "retract"]
    k_line = next(x for x in path.read_text().splitlines() if x.startswith("# springConstant:"))
    k_header = float(k_line.split(":")[1]) * 1e3  # N/m -> pN/nm
    assert curve.spring_constant == pytest.approx(k_header, rel=1e-12)
    assert curve.speed == pytest.approx(500.0, rel=1e-12)
    # the head really moved at that speed (smoothed capacitive sensor against time)
    assert curve.metadata["speed_measured_nm_per_s"] == pytest.approx(500.0, rel=2e-3)
    # the README: about 8 peaks between 150 and 260 nm, up to about 340 pN, pulling positive
    pulled = (curve.extension > 150.0) & (curve.extension < 260.0)
    assert 300.0 < curve.force[pulled].max() < 360.0


# ---------------------------------------------------------------- preprocessing


def _marko_siggia(x, contour_length, p):
    z = x / contour_length
    return KT / p * (0.25 / (1.0 - z) ** 2 - 0.25 + z)


def _rupture_extension(force, contour_length, p):
    """x with Eq. (1) = force, by bisection (independent of sb.wlc_extension)."""
    lo, hi = 0.0, 1.0 - 1e-12
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _marko_siggia(mid, 1.0, p) < force else (lo, mid)
    return 0.5 * (lo + hi) * contour_length


SAW_LC = np.array([60.0, 95.0, 130.0, 170.0])  # nm
SAW_FR = np.array([120.0, 180.0, 150.0, 250.0])  # pN
SAW_P = 0.4  # nm


def _sawtooth(noise, seed=0, offset=7.0, repulsive=True, dx=0.25, x_max=250.0):
    """Eq. (1) on each Lc until its rupture force, then the next; a repulsive wall
    (30 pN/nm) before the contact at x = 0, a baseline offset, Gaussian noise (pN)."""
    x = np.arange(-10.0 if repulsive else 0.0, x_max, dx)
    x_rupture = np.array(
        [_rupture_extension(F, L, SAW_P) for L, F in zip(SAW_LC, SAW_FR, strict=True)]
    )
    j = np.searchsorted(x_rupture, x)  # the segment each sample lies on
    attached = (x >= 0) & (j < len(SAW_LC))
    lc = SAW_LC[np.minimum(j, len(SAW_LC) - 1)]
    f = np.where(attached, _marko_siggia(np.where(attached, x, 0.0), lc, SAW_P), 0.0)
    f = np.where(x < 0, 30.0 * x, f)
    rng = np.random.default_rng(seed)
    return sb.AFMCurve(x, f + offset + rng.normal(0.0, noise, x.size), name=f"saw{seed}")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sawtooth_peaks_and_contour_lengths(seed):
    """10 pN noise: every rupture found, none extra, Lc within 3 %, contact within 1 nm."""
    prepared = sb.afm.prepare_curve(_sawtooth(noise=10.0, seed=seed))
    peaks = prepared.peaks
    assert len(peaks) == len(SAW_LC)
    assert abs(prepared.contact_extension) < 1.0  # the wall's zero is at x = 0
    assert prepared.noise == pytest.approx(10.0, rel=0.25)
    np.testing.assert_allclose(peaks.contour_length, SAW_LC, rtol=0.03)
    np.testing.assert_allclose(peaks.delta_contour_length, np.diff(SAW_LC), atol=3.0)
    # each peak just before its rupture, and the drop is most of the force
    x_rupture = [_rupture_extension(F, L, SAW_P) for L, F in zip(SAW_LC, SAW_FR, strict=True)]
    np.testing.assert_allclose(peaks.extension, x_rupture, atol=2.0)
    assert (peaks.force_drop > 0.5 * SAW_FR - 40.0).all()
    # branches tile the curve: each starts after the previous peak, ends at its own
    assert (peaks.branch_start[1:] > peaks.branch_end[:-1]).all()
    assert (peaks.branch_end >= peaks.index - 3).all()


def test_rupture_extensions_on_the_curves_own_axis():
    curve = _sawtooth(noise=10.0, seed=4)
    shifted = sb.AFMCurve(curve.extension + 40.0, curve.force, name="shifted")  # another origin
    x_rupture = [_rupture_extension(F, L, SAW_P) for L, F in zip(SAW_LC, SAW_FR, strict=True)]
    np.testing.assert_allclose(sb.afm.rupture_extensions(curve), x_rupture, atol=2.0)
    np.testing.assert_allclose(
        sb.afm.rupture_extensions(shifted), sb.afm.rupture_extensions(curve) + 40.0, atol=1e-9
    )


def test_noise_free_sawtooth_exact_contour_lengths():
    prepared = sb.afm.prepare_curve(_sawtooth(noise=0.0, offset=0.0, repulsive=False))
    assert prepared.contact_extension == 0.0 and prepared.noise == 0.0
    # the smoothed peak sits a sample or two before the rupture, still on Eq. (1)
    np.testing.assert_allclose(prepared.peaks.contour_length, SAW_LC, rtol=2e-3)


def test_late_detachment_baseline_refitted_past_the_last_rupture():
    """The last rupture (152.5 nm) lies in the far 20 % of a curve ending at 175 nm."""
    prepared = sb.afm.prepare_curve(_sawtooth(noise=10.0, seed=3, x_max=175.0))
    assert prepared.baseline_ok and len(prepared.peaks) == len(SAW_LC)
    assert prepared.curve.metadata["baseline_from_raw_nm"] > 152.5
    assert prepared.baseline[0] == pytest.approx(7.0, abs=3.0)  # the offset, pN
    assert prepared.noise == pytest.approx(10.0, rel=0.25)
    np.testing.assert_allclose(prepared.peaks.contour_length, SAW_LC, rtol=0.03)


def test_flat_curve_skipped_with_warning_and_counted():
    rng = np.random.default_rng(0)
    x = np.arange(-5.0, 300.0, 0.25)
    flat = sb.AFMCurve(x, np.where(x < 0, 30.0 * x, 0.0) + rng.normal(0, 10.0, x.size), name="flat")
    with pytest.warns(UserWarning, match="'flat': no rupture peak"):
        result = sb.afm.prepare_curves([_sawtooth(10.0), flat, _sawtooth(10.0, seed=1)])
    assert result.n_skipped == 1 and result.skipped == ["flat"]
    assert [p.name for p in result.curves] == ["saw0", "saw1"] and result.n_curves == 3


def test_preprocess_bad_input():
    with pytest.raises(ValueError, match="Preprocessing.far_fraction"):
        sb.afm.Preprocessing(far_fraction=1.5)
    x = np.linspace(0.0, 100.0, 50)
    with pytest.raises(ValueError, match="'nan': non-finite"):
        sb.afm.prepare_curve(sb.AFMCurve(x, np.where(x > 50, np.nan, 0.0), name="nan"))
    with pytest.raises(ValueError, match="'down'.*does not increase"):
        sb.afm.prepare_curve(sb.AFMCurve(x[::-1], x, name="down"))


# ---------------------------------------------------------------- per-peak WLC fit


def test_fit_branch_recovers_noise_free_wlc():
    x = np.linspace(0.0, 92.0, 300)
    fit = sb.afm.fit_branch(x, _marko_siggia(x, 100.0, 0.5), persistence_length=0.4)
    assert fit.persistence_length == pytest.approx(0.5, rel=1e-3)
    assert fit.contour_length == pytest.approx(100.0, rel=1e-3)
    assert np.sqrt(np.mean(fit.residuals**2)) < 1e-6


def test_fit_per_peak_on_sawtooth():
    exact = sb.afm.fit_per_peak(
        sb.afm.prepare_curve(_sawtooth(noise=0.0, offset=0.0, repulsive=False))
    )
    np.testing.assert_allclose(exact.persistence_length, SAW_P, rtol=1e-3)
    np.testing.assert_allclose(exact.contour_length, SAW_LC, rtol=1e-3)
    assert exact.n_params == 8 and exact.rms_total < 1e-6
    noisy = sb.afm.fit_per_peak(sb.afm.prepare_curve(_sawtooth(noise=10.0, seed=1)))
    # with 10 pN noise: the residual RMS is the noise, (p, L) within 4 standard errors
    assert noisy.rms_total == pytest.approx(10.0, rel=0.15)
    assert (np.abs(noisy.persistence_length - SAW_P) < 4 * noisy.persistence_length_se).all()
    assert (np.abs(noisy.contour_length - SAW_LC) < 4 * noisy.contour_length_se + 0.5).all()


# ---------------------------------------------------------------- vendor files, units, errors


def test_jpk_force_files_load_as_their_text_exports(afm_dir):
    """The five .jpk-force files (zip: header.properties, binary channels, conversions) give the
    retract curve of their text exports: the same samples, speed and spring constant."""
    files = sorted((afm_dir / "fodis" / "jpk-force").glob("force-save-*.jpk-force"))
    if not files:
        pytest.skip(f"no .jpk-force files in {afm_dir / 'fodis' / 'jpk-force'}")
    assert len(files) == 5
    for path in files:
        (binary,) = sb.load_afm(path)
        (text,) = sb.load_afm(afm_dir / "fodis" / f"jpk-{path.stem}.txt")
        assert binary.metadata["format"] == "jpk-force"
        assert binary.metadata["segments"] == ["extend", "pause", "retract"]
        assert len(binary) == len(text) == 4096
        # the export prints 8 digits; the separation is a float32 around its 15 µm offset
        np.testing.assert_allclose(binary.extension, text.extension, rtol=0, atol=1e-3)  # nm
        np.testing.assert_allclose(binary.force, text.force, rtol=1e-6, atol=1e-3)  # pN
        assert binary.speed == pytest.approx(text.speed, rel=1e-12) == 500.0
        assert binary.spring_constant == pytest.approx(text.spring_constant, rel=1e-12)


def test_jpk_force_broken_archive_named(tmp_path):
    import zipfile

    path = tmp_path / "x.jpk-force"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("segments/0/segment-header.properties", "force-segment-header.num-points=1\n")
    with pytest.raises(ValueError, match=re.escape(f"{path}: no header.properties")):
        sb.load_afm(path)


def test_bruker_text_export_with_unit_header(afm_dir):
    path = afm_dir / "bruker" / "Bruker_extracted_file1.txt"
    if not path.exists():
        pytest.skip(f"{path} not found")
    (curve,) = sb.load_afm(path)
    assert curve.metadata["units"] == ["nm", "nN"] and curve.metadata["format"] == "units"
    assert len(curve) == 2048
    assert np.all(np.diff(curve.extension) >= 0)  # put in retraction order
    assert 0.0 < curve.extension[0] < 1.0 and 469.0 < curve.extension[-1] < 470.0  # nm
    # nN -> pN, and the sign fixed by the shape: the contact presses (negative, ~ -2 nN),
    # the sawtooth pulls (positive, ~ 100 pN)
    assert curve.metadata["force_sign_flipped"] is True
    assert -2300.0 < curve.force[:20].mean() < -1900.0
    far = (curve.extension > 10.0) & (curve.extension < 100.0)
    assert 100.0 < curve.force[far].max() < 150.0


@pytest.mark.parametrize(
    "header,encoding,sep,length,force",
    [
        ("\u00b5m\tnN", "latin-1", "\t", 1e3, 1e3),  # NanoScope: "µm" as the byte 0xB5
        ("  \u00b5m   \u00b5N  ", "utf-8", "   ", 1e3, 1e6),  # UTF-8 µ, padded with spaces
        ("\u03bcm  pN", "utf-8", "  ", 1e3, 1.0),  # the Greek letter mu
        ("um\tnN", "ascii", "\t", 1e3, 1e3),
        ("pm  uN", "ascii", " ", 1e-3, 1e6),
        ("nm\tpN", "latin-1", " \t ", 1.0, 1.0),
    ],
)
def test_unit_header_in_any_encoding_separator_and_padding(
    tmp_path, header, encoding, sep, length, force
):
    """A units text export reads whatever its header's encoding (Latin-1 or UTF-8 µ, "um"),
    column separator or padding, converted to nm and pN."""
    x = np.linspace(0.0, 0.3, 200)  # in the file's length unit
    f = 0.05 * np.sin(40.0 * x) - 0.5 * (x < 0.01)  # in its force unit; the contact presses
    rows = [f"  {a:.6f}{sep}{b:.6f}  " for a, b in zip(x, f, strict=True)]
    path = tmp_path / "nanoscope.txt"
    path.write_bytes(("\n".join([header, *rows]) + "\n").encode(encoding))
    (curve,) = sb.load_afm(path)
    assert curve.metadata["format"] == "units"
    assert curve.metadata["force_sign_flipped"] is False
    np.testing.assert_allclose(curve.extension, np.round(x, 6) * length, rtol=1e-12)
    np.testing.assert_allclose(curve.force, np.round(f, 6) * force, rtol=1e-12, atol=1e-9)


def test_implausible_magnitudes_name_the_unit_mistake(tmp_path, afm_dir):
    path = afm_dir / "bruker" / "Bruker_extracted_file1.txt"
    if not path.exists():
        pytest.skip(f"{path} not found")
    bare = tmp_path / "bruker_no_header.txt"
    bare.write_text("\n".join(path.read_text().splitlines()[1:]) + "\n")  # a temporary copy
    with pytest.raises(ValueError) as err:
        sb.load_afm(bare)
    msg = str(err.value)
    assert msg.startswith(f"{bare}: curve 'bruker_no_header#0': force reaches 4.69e+14 pN")
    assert "units are probably wrong" in msg and "unit header line" in msg
    # the same for an extension: a CSV in m read as nm
    save_csv(sb.AFMCurve(np.array([0.0, 2e5]), np.array([0.0, 10.0]), name="m"), tmp_path / "m.csv")
    with pytest.raises(ValueError, match=r"extension reaches 2e\+05 nm.*extension_nm"):
        sb.load_afm(tmp_path / "m.csv")
    # a unit header line that names no known units is an error on its line
    (tmp_path / "u.txt").write_text("nm  nN\n1 2\n")
    assert sb.load_afm(tmp_path / "u.txt")[0].force[0] == pytest.approx(2000.0)
    (tmp_path / "v.txt").write_text("nm  kg\n1 2\n")
    with pytest.raises(ValueError, match=r"v.txt:1: not a number: 'nm'"):
        sb.load_afm(tmp_path / "v.txt")


def test_jpk_all_nan_force_refused_at_load(tmp_path):
    x, f = _curve(20, 4)
    _write_jpk(tmp_path / "a.txt", [("retract", x, np.full_like(f, np.nan))])
    with pytest.raises(ValueError, match="force .vDeflection. or separation is NaN in every one"):
        sb.load_afm(tmp_path / "a.txt")
    # a few NaN rows are left out and counted
    f[3] = np.nan
    _write_jpk(tmp_path / "b.txt", [("retract", x, f)])
    (curve,) = sb.load_afm(tmp_path / "b.txt")
    assert len(curve) == 19 and curve.metadata["dropped_nonfinite_rows"] == 1


def test_third_party_reader_errors_become_value_errors(tmp_path, monkeypatch):
    """afmformats signals unreadable files with a BaseException subclass, which
    `except Exception` does not catch; the loader turns it into its ValueError."""
    import types

    class ReaderError(BaseException):
        pass

    def load_data(path):
        raise ReaderError("make sure you are working with raw data")

    fake = types.SimpleNamespace(load_data=load_data)
    monkeypatch.setitem(__import__("sys").modules, "afmformats", fake)
    path = tmp_path / "x.ibw"
    path.write_bytes(b"\x00\x01")
    with pytest.raises(ValueError) as err:
        sb.load_afm(path)
    assert str(err.value) == (
        f"{path}: afmformats cannot read it: ReaderError: make sure you are working with raw data"
    )

    def interrupted(path):
        raise KeyboardInterrupt

    fake.load_data = interrupted  # Ctrl-C is not a reader error
    with pytest.raises(KeyboardInterrupt):
        sb.load_afm(path)


def test_afmformats_errors_wrapped_without_its_traceback(tmp_path, capfd):
    pytest.importorskip("afmformats", reason="optional extra 'afm' not installed")
    for name, content in (("bad.ibw", b"\x00\x01garbage"), ("bad.tab", b"garbage")):
        path = tmp_path / name
        path.write_bytes(content)
        with pytest.raises(ValueError, match=re.escape(f"{path}: afmformats cannot read it: ")):
            sb.load_afm(path)
    assert "Traceback" not in capfd.readouterr().err  # afmformats logs one unless silenced


def test_one_measurement_in_two_formats_is_one_curve(afm_dir):
    """A JPK text export beside its .jpk-force file: one measurement, read once (a
    warning names both); duplicates="error" refuses, "keep" keeps both; other curves
    are never taken for copies."""
    text = [afm_dir / "fodis" / f"jpk-force-save-{n}.txt" for n in ("0441", "0446")]
    native = [
        afm_dir / "fodis" / "jpk-force" / f"force-save-{n}.jpk-force" for n in ("0446", "0502")
    ]
    with pytest.warns(
        UserWarning, match=r"'force-save-0446' .* is the measurement of 'jpk-force-save-0446'"
    ):
        curves = sb.load_afm([*text, *native])
    assert [c.name for c in curves] == [
        "jpk-force-save-0441",
        "jpk-force-save-0446",
        "force-save-0502",
    ]
    with pytest.raises(ValueError, match="read twice"):
        sb.load_afm([*text, *native], duplicates="error")
    assert len(sb.load_afm([*text, *native], duplicates="keep")) == 4
    with pytest.raises(ValueError, match="duplicates must be one of"):
        sb.load_afm(text, duplicates="first")
    # the 104 CNGA1 curves of one file are 104 measurements
    assert len(sb.load_afm(afm_dir / "fodis" / "CNGA1_104_selected.txt", duplicates="error")) == 104
