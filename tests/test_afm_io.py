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
    assert sb.load_afm(path)[0].name == "jpk-force-save-0001"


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
    save_csv(sb.AFMCurve(x, f, name="c"), tmp_path / "c.csv")
    (tmp_path / "README.md").write_text("not a curve")
    curves = sb.load_afm(tmp_path)
    assert [c.name for c in curves] == ["a#0", "a#1", "b", "c"]
    assert len(sb.load_afm([tmp_path / "b.txt", tmp_path / "c.csv"])) == 2
    monkeypatch.setitem(__import__("sys").modules, "afmformats", None)  # not installed
    (tmp_path / "d.jpk-force").write_bytes(b"\x00")
    with pytest.raises(ImportError, match=r"sbhl-jax\[afm\]"):
        sb.load_afm(tmp_path / "d.jpk-force")
    with pytest.raises(FileNotFoundError, match="nope"):
        sb.load_afm(tmp_path / "nope.txt")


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
    # the README: about 8 peaks between 150 and 260 nm, up to about 340 pN, pulling positive
    pulled = (curve.extension > 150.0) & (curve.extension < 260.0)
    assert 300.0 < curve.force[pulled].max() < 360.0
