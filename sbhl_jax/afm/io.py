"""Loaders of AFM force spectroscopy files, normalised to nm, pN and tension > 0.

Formats (docs/afm.md):
- Fodis text (`load_fodis`): no header, whitespace separated, two columns per
  curve: column 2i force (N, tension positive), column 2i+1 tip-sample
  separation (m). Shorter curves are padded with NaN rows, which are dropped.
- JPK text export (`load_jpk`): `# key: value` header lines, segments opened by
  `# segmentIndex:`; the retract segment is kept, its vDeflection (N, pulling
  negative) flipped so that tension is positive.
- Plain CSV (`load_csv`): header `extension_nm,force_pN`, optional `# key: value`
  comment lines (`speed_nm_per_s`, `spring_constant_pN_per_nm`).
- Text with a unit header line (`load_units_text`): a Bruker NanoScope export,
  two columns, separation and force, under a line naming their units (`nm  nN`).
- JPK `.jpk-force` files saved by JPK data processing (`load_jpk_force`): a zip of
  `header.properties` and binary channels, read natively (afmformats reads raw files only).
- Anything else through `afmformats` (optional extra `afm`); its errors become ValueError.

Every curve is checked against what an AFM can measure (|force| <= 1e6 pN,
|extension| <= 1e5 nm): a file read in the wrong units is refused, naming the
likely mistake, instead of loading as nonsense.

Extensions are the separation the file stores (zero at the surface, as the
instrument defines it); `preprocess` moves the origin to the detected contact.
Malformed files raise ValueError naming the file and the line.
"""

from __future__ import annotations

import logging
import os
import pathlib
import warnings
import zipfile
from collections.abc import Iterable

import numpy as np

from .curves import AFMCurve

N_TO_PN = 1e12
M_TO_NM = 1e9
N_PER_M_TO_PN_PER_NM = 1e3  # 1 N/m = 1e12 pN / 1e9 nm

#: Suffixes `load_afm` reads itself; any other file goes to afmformats.
TEXT_SUFFIXES = (".txt", ".dat", ".tsv", ".csv")
#: Vendor files afmformats reads (its recipes); a directory's other files are ignored.
VENDOR_SUFFIXES = (".jpk-force", ".jpk-force-map", ".jpk-qi-data", ".ibw", ".h5", ".hdf5", ".tab")

CSV_COLUMNS = ("extension_nm", "force_pN")

#: Largest magnitudes a single-molecule AFM curve can hold: 1 µN (a cantilever would break
#: first) and 100 µm (the longest piezo travel). Beyond, the file's units were misread.
MAX_FORCE_PN = 1e6
MAX_EXTENSION_NM = 1e5

#: Length and force units of a unit header line, as factors to nm and pN.
LENGTH_UNITS = {"m": 1e9, "mm": 1e6, "um": 1e3, "µm": 1e3, "nm": 1.0, "pm": 1e-3, "a": 0.1}
FORCE_UNITS = {"n": 1e12, "mn": 1e9, "un": 1e6, "µn": 1e6, "nn": 1e3, "pn": 1.0, "fn": 1e-3}

#: What each format assumes, for the message when magnitudes say the units were wrong.
UNIT_HINTS = {
    "fodis": "a file without a header is read as Fodis columns, force in N and separation in m; "
    "a file in nm and nN (a Bruker NanoScope export) needs its unit header line, e.g. 'nm  nN'",
    "csv": "the CSV columns extension_nm and force_pN must hold nm and pN",
    "jpk": "the JPK '# units:' line must name the columns' units (m, N)",
    "units": "the unit header line must name the columns' units",
    "jpk-force": "the .jpk-force conversion properties did not give m and N",
    "afmformats": "afmformats returned other units than m and N",
}


def _parse_rows(lines, linenos, path, delimiter=None):
    """Float rows of equal length; a bad token raises naming file and line."""
    try:  # numpy's C parser first; the slow scan only runs to name the bad line
        return np.loadtxt(lines, dtype=float, delimiter=delimiter, comments=None, ndmin=2)
    except ValueError:
        pass
    for line, lineno in zip(lines, linenos, strict=True):
        for token in line.split(delimiter):
            if not _is_float(token):
                raise ValueError(f"{path}:{lineno}: not a number: {token.strip()!r}") from None
    raise ValueError(f"{path}: unreadable numbers (lines {linenos[0]}-{linenos[-1]})")


def _is_float(token):
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_lines(path):
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    raw = path.read_bytes()
    if b"\x00" in raw[:4096]:  # text exports hold no NUL byte; binaries nearly always do
        raise ValueError(
            f"{path}: a binary file, not a text export (vendor binaries need their own "
            f"suffix: {', '.join(VENDOR_SUFFIXES)})"
        )
    return path, _decode(raw).splitlines()


def _decode(raw: bytes) -> str:
    """A text export's bytes as text: UTF-8, else Latin-1 (NanoScope writes "µm" as the
    single byte 0xB5; every byte is a Latin-1 character, so this never fails)."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def load_fodis(path) -> list[AFMCurve]:
    """Curves of a Fodis two-columns-per-curve text file (force N, separation m)."""
    path, lines = _read_lines(path)
    rows, linenos, n_cols = [], [], None
    for lineno, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        if n_cols is None:
            n_cols = len(tokens)
            if n_cols % 2:
                raise ValueError(
                    f"{path}:{lineno}: {n_cols} columns; a Fodis file has two per curve "
                    "(force N, separation m)"
                )
        elif len(tokens) != n_cols:
            raise ValueError(f"{path}:{lineno}: {len(tokens)} columns, the first row has {n_cols}")
        rows.append(line)
        linenos.append(lineno)
    if not rows:
        raise ValueError(f"{path}: no data rows")
    data = _parse_rows(rows, linenos, path)
    curves = []
    for i in range(n_cols // 2):
        force, separation = data[:, 2 * i], data[:, 2 * i + 1]
        keep = np.isfinite(force) & np.isfinite(separation)
        if not keep.any():
            raise ValueError(
                f"{path}: curve {i} (columns {2 * i + 1}-{2 * i + 2}) has no finite row"
            )
        # NaN only pads the tail of a shorter curve; a hole inside one is damage
        last = int(np.flatnonzero(keep)[-1])
        if not keep[: last + 1].all():
            row = int(np.flatnonzero(~keep[: last + 1])[0])
            raise ValueError(
                f"{path}: curve {i}: non-finite value inside the curve at data row {row + 1}"
            )
        curves.append(
            AFMCurve(
                extension=separation[keep] * M_TO_NM,
                force=force[keep] * N_TO_PN,
                name=f"{path.stem}#{i}",
                source=str(path),
                metadata={"format": "fodis", "index": i, "padding_rows": int((~keep).sum())},
            )
        )
    return curves


def _header_value(text):
    text = text.strip()
    try:
        return float(text)
    except ValueError:
        return text


def _comment_entry(stripped: str):
    """(key, value) of a `# key: value` header line (value parsed), None for other comments."""
    key, sep, value = stripped[1:].partition(":")
    return (key.strip(), _header_value(value)) if sep else None


def _jpk_text_segments(path, lines):
    """(file header, segments) of a JPK text export: per segment its header, data rows
    (text), their line numbers and the line of its `# segmentIndex:`."""
    header: dict = {}  # the file's header, before the first segment
    segments: list[dict] = []
    for lineno, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            entry = _comment_entry(stripped)
            if entry is None:
                continue
            key, value = entry
            if key == "segmentIndex":
                segments.append({"header": {}, "rows": [], "linenos": [], "line": lineno})
            target = segments[-1]["header"] if segments else header
            target[key] = value
            continue
        if not segments:
            raise ValueError(f"{path}:{lineno}: data before any '# segmentIndex:' line")
        seg = segments[-1]
        columns = str(seg["header"].get("columns", "")).split()
        tokens = stripped.split()
        if columns and len(tokens) != len(columns):
            raise ValueError(
                f"{path}:{lineno}: {len(tokens)} columns, the segment's '# columns:' names "
                f"{len(columns)}"
            )
        seg["rows"].append(stripped)
        seg["linenos"].append(lineno)
    return header, segments


def _jpk_text_speed(h, header, columns, data):
    """(speed, measured speed) nm/s of a JPK retract segment (its header h, the file's
    header, its columns and data): the header's, else the measured one (or None)."""
    # the JPK header names the retract travel and its duration
    z_start = h.get(
        "force-settings.relative-z-start", header.get("force-settings.relative-z-start")
    )
    t_retract = h.get(
        "force-settings.retract-scan-time", header.get("force-settings.retract-scan-time")
    )
    speed = None
    if isinstance(z_start, float) and isinstance(t_retract, float) and t_retract > 0:
        speed = abs(z_start) * M_TO_NM / t_retract
    # the measured head height against time: a check on the header, and the speed
    # when the header does not give it
    measured = None
    for height in ("smoothedCapacitiveSensorHeight", "capacitiveSensorHeight", "height"):
        if height in columns and "time" in columns and len(data) > 2:
            t = data[:, columns.index("time")]
            if np.ptp(t) > 0:
                slope = np.polyfit(t, data[:, columns.index(height)], 1)[0]
                measured = abs(float(slope)) * M_TO_NM
            break
    if speed is None:
        speed = measured
    return speed, measured


def load_jpk(path) -> AFMCurve:
    """The retract segment of a JPK text export, tension positive, nm and pN.

    speed (nm/s) = relative-z-start / retract-scan-time (else the slope of the
    measured head height against time, kept in metadata either way);
    spring_constant (pN/nm) from the retract segment's `springConstant` (N/m).
    """
    path, lines = _read_lines(path)
    header, segments = _jpk_text_segments(path, lines)
    names = [str(s["header"].get("segment", "")) for s in segments]
    if "retract" not in names:
        raise ValueError(
            f"{path}:{len(lines)}: no retract segment ('# segment: retract') in the file; "
            f"segments found: {names}"
        )
    seg = segments[names.index("retract")]
    h, where = seg["header"], f"{path}:{seg['line']}"
    columns = str(h.get("columns", "")).split()
    units = str(h.get("units", "")).split()
    for needed in ("tipSampleSeparation", "vDeflection"):
        if needed not in columns:
            raise ValueError(f"{where}: retract segment has no {needed!r} column: {columns}")
    if not seg["rows"]:
        raise ValueError(f"{where}: retract segment has no data rows")
    data = _parse_rows(seg["rows"], seg["linenos"], path)
    i_x, i_f = columns.index("tipSampleSeparation"), columns.index("vDeflection")
    unit_of = dict(zip(columns, units, strict=False))
    spring = h.get("springConstant", header.get("springConstant"))
    spring = float(spring) * N_PER_M_TO_PN_PER_NM if isinstance(spring, float) else None
    if unit_of.get("tipSampleSeparation", "m") != "m":
        raise ValueError(
            f"{where}: tipSampleSeparation in {unit_of['tipSampleSeparation']!r}, not m"
        )
    deflection = data[:, i_f]
    f_unit = unit_of.get("vDeflection", "N")
    if f_unit == "N":
        force = -deflection * N_TO_PN
    elif f_unit == "m" and spring is not None:  # F = k d
        force = -deflection * M_TO_NM * spring
    else:
        raise ValueError(f"{where}: vDeflection in {f_unit!r}; need N, or m with a springConstant")

    finite = np.isfinite(force) & np.isfinite(data[:, i_x])
    if not finite.any():
        raise ValueError(
            f"{where}: the retract segment's force (vDeflection) or separation is NaN in every "
            f"one of its {len(force)} rows: nothing to fit"
        )
    speed, measured = _jpk_text_speed(h, header, columns, data)
    metadata = {
        "format": "jpk",
        "segments": names,
        "segment_points": [len(s["rows"]) for s in segments],
        "speed_measured_nm_per_s": measured,
        "columns": columns,
        "units": units,
        "header": header,
        "retract_header": h,
    }
    if not finite.all():  # a few NaN rows (a dropped sample): left out, and counted
        metadata["dropped_nonfinite_rows"] = int((~finite).sum())
    return AFMCurve(
        extension=data[finite, i_x] * M_TO_NM,
        force=force[finite],
        name=path.stem,
        source=str(path),
        speed=speed,
        spring_constant=spring,
        metadata=metadata,
    )


def load_csv(path) -> AFMCurve:
    """A curve from a CSV with header `extension_nm,force_pN` (nm, pN, tension > 0)."""
    path, lines = _read_lines(path)
    meta: dict = {}
    header, rows, linenos = None, [], []
    for lineno, line in enumerate(lines, start=1):
        stripped = line.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            entry = _comment_entry(stripped)
            if entry is not None:
                meta[entry[0]] = entry[1]
            continue
        tokens = [t.strip() for t in stripped.split(",")]
        if header is None:
            header = tokens
            missing = [c for c in CSV_COLUMNS if c not in header]
            if missing:
                raise ValueError(
                    f"{path}:{lineno}: header {header} lacks {missing}; expected "
                    f"'{','.join(CSV_COLUMNS)}'"
                )
            continue
        if len(tokens) != len(header):
            raise ValueError(f"{path}:{lineno}: {len(tokens)} fields, the header has {len(header)}")
        rows.append(stripped)
        linenos.append(lineno)
    if header is None or not rows:
        raise ValueError(f"{path}: no data rows under a '{','.join(CSV_COLUMNS)}' header")
    data = _parse_rows(rows, linenos, path, delimiter=",")
    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        raise ValueError(f"{path}:{linenos[int(np.argmax(bad))]}: non-finite value")
    speed = meta.pop("speed_nm_per_s", None)
    spring = meta.pop("spring_constant_pN_per_nm", None)
    return AFMCurve(
        extension=data[:, header.index("extension_nm")],
        force=data[:, header.index("force_pN")],
        name=str(meta.pop("name", path.stem)),
        source=str(path),
        speed=float(speed) if isinstance(speed, float) else None,
        spring_constant=float(spring) if isinstance(spring, float) else None,
        metadata={"format": "csv", **meta},
    )


def save_csv(curve: AFMCurve, path) -> pathlib.Path:
    """Write a curve in the format `load_csv` reads (round trip, float64 to 17 digits)."""
    path = pathlib.Path(path)
    lines = [f"# name: {curve.name}"]
    if curve.speed is not None:
        lines.append(f"# speed_nm_per_s: {curve.speed!r}")
    if curve.spring_constant is not None:
        lines.append(f"# spring_constant_pN_per_nm: {curve.spring_constant!r}")
    lines.append(",".join(CSV_COLUMNS))
    lines += [
        f"{x!r},{f!r}" for x, f in zip(curve.extension.tolist(), curve.force.tolist(), strict=True)
    ]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _unit_factors(tokens):
    """(length factor to nm, force factor to pN) of a unit header line, or None if it is not one."""
    if len(tokens) != 2:
        return None
    length = LENGTH_UNITS.get(tokens[0].strip("[]()").replace("μ", "µ"))
    force = FORCE_UNITS.get(tokens[1].strip("[]()").replace("μ", "µ").lower())
    return None if length is None or force is None else (length, force)


def load_units_text(path) -> AFMCurve:
    """A two-column text curve (separation, force) under a unit header line (`nm  nN`).

    This is how Bruker NanoScope exports a force curve. The sign of the force is
    decided by the curve's shape, not assumed: the contact region (the smallest
    separations, where the tip presses on the surface) must come out compressive,
    i.e. negative, so a file whose contact force is positive (Bruker's repulsive-positive
    convention) is flipped (`metadata["force_sign_flipped"]`). Rows are put in order of
    increasing separation, the retraction's order."""
    path, lines = _read_lines(path)
    factors, rows, linenos = None, [], []
    for lineno, line in enumerate(lines, start=1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        if factors is None:
            factors = _unit_factors(tokens)
            if factors is None:
                raise ValueError(
                    f"{path}:{lineno}: expected a unit header line naming a length and a force "
                    f"unit (e.g. 'nm  nN'), got {line.strip()!r}"
                )
            unit_line = lineno
            continue
        if len(tokens) != 2:
            raise ValueError(f"{path}:{lineno}: {len(tokens)} columns, the unit header has 2")
        rows.append(line)
        linenos.append(lineno)
    if not rows:
        raise ValueError(f"{path}: no data rows under the unit header line")
    data = _parse_rows(rows, linenos, path)
    if not np.isfinite(data).all():
        raise ValueError(
            f"{path}:{linenos[int(np.argmax(~np.isfinite(data).all(1)))]}: non-finite value"
        )
    x, f = data[:, 0] * factors[0], data[:, 1] * factors[1]
    order = np.argsort(x, kind="stable")
    x, f = x[order], f[order]
    n_contact = max(len(x) // 50, 3)  # the 2 % closest to the surface
    # too short a curve to tell its contact region: the force is kept as written
    flip = len(x) > 2 * n_contact and bool(np.median(f[:n_contact]) > np.median(f[n_contact:]))
    return AFMCurve(
        extension=x,
        force=-f if flip else f,
        name=path.stem,
        source=str(path),
        metadata={
            "format": "units",
            "units": lines[unit_line - 1].split(),
            "force_sign_flipped": flip,
            "reordered": bool(np.any(order != np.arange(len(order)))),
        },
    )


def _properties(text: str) -> dict:
    """A Java .properties text as a dict of strings (JPK headers; `\\:` unescaped)."""
    out = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line[0] in "#!":
            continue
        key, sep, value = line.partition("=")
        if sep:
            out[key.strip()] = value.strip().replace("\\:", ":").replace("\\=", "=")
    return out


#: JPK channel data types (big-endian) and whether their values go through the encoder.
_JPK_DTYPES = {
    "float-data": ">f4",
    "float": ">f4",
    "double-data": ">f8",
    "double": ">f8",
    "integer-data": ">i4",
    "memory-integer-data": ">i4",
    "short-data": ">i2",
    "short": ">i2",
    "memory-short-data": ">i2",
    "long-data": ">i8",
}


def _jpk_channel(zf, path, seg: str, seg_props: dict, shared: dict, channel: str):
    """(values in the channel's default calibrated unit, that unit, the conversion chain).

    JPK's recipe: raw numbers -> encoder scaling (integer data) -> the conversions from the
    base calibration slot up to the default one, each `offset + multiplier * value`."""
    idx = seg_props.get(f"channel.{channel}.lcd-info.*")
    if idx is not None:
        prefix, props = f"lcd-info.{idx}.", shared
    else:  # files without shared-data keep the channel's description in the segment header
        prefix, props = f"channel.{channel}.", seg_props
    info = {k[len(prefix) :]: v for k, v in props.items() if k.startswith(prefix)}
    kind = info.get("type", seg_props.get(f"channel.{channel}.data.type", ""))
    if kind == "raster-data":
        n = int(seg_props[f"channel.{channel}.data.num-points"])
        start = float(seg_props[f"channel.{channel}.data.start"])
        step = float(seg_props[f"channel.{channel}.data.step"])
        return start + step * np.arange(n), info.get("unit.unit", ""), []
    if kind not in _JPK_DTYPES:
        raise ValueError(f"{path}: segment {seg}: channel {channel!r} has data type {kind!r}")
    name = seg_props.get(f"channel.{channel}.data.file.name", f"channels/{channel}.dat")
    raw = np.frombuffer(zf.read(f"segments/{seg}/{name}"), dtype=_JPK_DTYPES[kind]).astype(float)
    unit = info.get("unit.unit", "")
    if "encoder.scaling.multiplier" in info:
        raw = (
            float(info.get("encoder.scaling.offset", 0.0))
            + float(info["encoder.scaling.multiplier"]) * raw
        )
        unit = info.get("encoder.scaling.unit.unit", unit)
    conv = "conversion-set.conversion."
    target = info.get("conversion-set.conversions.default", "")
    base = info.get("conversion-set.conversions.base", "")
    chain = []
    while target and target != base and info.get(f"{conv}{target}.defined") == "true":
        chain.append(target)
        target = info.get(f"{conv}{target}.base-calibration-slot", "")
        if len(chain) > 10:
            raise ValueError(f"{path}: channel {channel!r}: circular JPK conversions")
    for c in reversed(chain):
        style = info.get(f"{conv}{c}.scaling.style", "offsetmultiplier")
        if style != "offsetmultiplier":
            raise ValueError(f"{path}: channel {channel!r}: JPK scaling style {style!r}")
        raw = (
            float(info.get(f"{conv}{c}.scaling.offset", 0.0))
            + float(info[f"{conv}{c}.scaling.multiplier"]) * raw
        )
        unit = info.get(f"{conv}{c}.scaling.unit.unit", unit)
    factors = {c: float(info[f"{conv}{c}.scaling.multiplier"]) for c in chain}
    return raw, unit, factors


def load_jpk_force(path) -> AFMCurve:
    """The retract segment of a `.jpk-force` file saved by JPK data processing (a zip).

    Read as JPK documents it: `header.properties` (and `shared-data/header.properties`)
    describe each channel (`lcd-info`: data type, encoder, conversions); each segment has
    `segment-header.properties` and `channels/<name>.dat`. Separation: tipSampleSeparation
    (m); force: vDeflection in its force calibration (N), flipped to tension positive;
    spring constant: the force conversion's multiplier (N/m); speed: relative-z-start /
    retract-scan-time, as for the text export. The same numbers as `load_jpk` on the
    file's text export."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as err:
        raise ValueError(f"{path}: not a .jpk-force archive (a zip): {err}") from None
    with zf:
        names = set(zf.namelist())
        if "header.properties" not in names:
            raise ValueError(f"{path}: no header.properties in the archive: not a JPK force file")
        header = _properties(zf.read("header.properties").decode("latin-1"))
        shared = {}
        if "shared-data/header.properties" in names:
            shared = _properties(zf.read("shared-data/header.properties").decode("latin-1"))
        segs = sorted(
            {n.split("/")[1] for n in names if n.startswith("segments/") and n.count("/") >= 2},
            key=lambda v: int(v) if v.isdigit() else 0,
        )
        styles, seg_props = [], {}
        for seg in segs:
            key = f"segments/{seg}/segment-header.properties"
            if key not in names:
                continue
            props = _properties(zf.read(key).decode("latin-1"))
            seg_props[seg] = props
            styles.append(props.get("force-segment-header.settings.style", ""))
        if "retract" not in styles:
            raise ValueError(f"{path}: no retract segment; segment styles found: {styles}")
        seg = list(seg_props)[styles.index("retract")]
        props = seg_props[seg]
        try:
            x, x_unit, _ = _jpk_channel(zf, path, seg, props, shared, "tipSampleSeparation")
            d, d_unit, d_factors = _jpk_channel(zf, path, seg, props, shared, "vDeflection")
        except KeyError as err:
            raise ValueError(f"{path}: segment {seg}: missing JPK property or file {err}") from None
    if x_unit != "m" or d_unit != "N":
        raise ValueError(
            f"{path}: tipSampleSeparation in {x_unit!r} and vDeflection in {d_unit!r}; need m and N"
        )
    if len(x) != len(d):
        raise ValueError(f"{path}: segment {seg}: {len(x)} separations but {len(d)} forces")
    spring = d_factors.get("force")  # N/m: JPK's force calibration is F = k · deflection
    force = -d * N_TO_PN
    finite = np.isfinite(force) & np.isfinite(x)
    if not finite.any():
        raise ValueError(f"{path}: segment {seg}: force or separation is NaN in every row")

    def setting(name):
        for key in (f"force-scan-series.header.force-settings.{name}", f"force-settings.{name}"):
            if key in header:
                try:
                    return float(header[key])
                except ValueError:
                    return None
        return None

    z_start, t_retract = setting("relative-z-start"), setting("retract-scan-time")
    speed = abs(z_start) * M_TO_NM / t_retract if z_start and t_retract else None
    return AFMCurve(
        extension=x[finite] * M_TO_NM,
        force=force[finite],
        name=path.stem,
        source=str(path),
        speed=speed,
        spring_constant=spring * N_PER_M_TO_PN_PER_NM if spring else None,
        metadata={
            "format": "jpk-force",
            "segments": styles,
            "segment_points": [
                int(p.get("force-segment-header.num-points", 0)) for p in seg_props.values()
            ],
            "header": header,
            "retract_header": props,
            **({"dropped_nonfinite_rows": int((~finite).sum())} if not finite.all() else {}),
        },
    )


def _sniff(path, lines_to_read=100):
    """'jpk', 'csv', 'units' or 'fodis' from a text file's first lines."""
    with open(path, "rb") as fh:
        head = _decode(b"".join(fh.readline() for _ in range(lines_to_read))).splitlines(True)
    for line in head:
        s = line.strip()
        if s.startswith("# TEXT EXPORT") or s.startswith("# segmentIndex"):
            return "jpk"
        if not s or s.startswith("#"):
            continue
        if s.split(",")[0].strip() == CSV_COLUMNS[0]:
            return "csv"
        return "units" if _unit_factors(s.split()) is not None else "fodis"
    return "jpk" if any(line.startswith("#") for line in head) else "fodis"


def _check_magnitudes(curves, path, kind):
    """Refuse curves no AFM produces: their file was read in the wrong units."""
    for c in curves:
        f = np.abs(c.force[np.isfinite(c.force)])
        x = np.abs(c.extension[np.isfinite(c.extension)])
        f_max = float(f.max()) if f.size else 0.0
        x_max = float(x.max()) if x.size else 0.0
        if f_max > MAX_FORCE_PN or x_max > MAX_EXTENSION_NM:
            what = (
                f"force reaches {f_max:.3g} pN (an AFM measures below {MAX_FORCE_PN:.0e} pN)"
                if f_max > MAX_FORCE_PN
                else f"extension reaches {x_max:.3g} nm (an AFM travels below {MAX_EXTENSION_NM:.0e} nm)"
            )
            raise ValueError(
                f"{path}: curve {c.name!r}: {what}: the units are probably wrong; "
                f"{UNIT_HINTS.get(kind, '')}"
            )
    return curves


def _load_afmformats(path) -> list[AFMCurve]:
    try:
        import afmformats  # the optional extra 'afm': imported where it is needed
    except ImportError as err:
        raise ImportError(
            f"{path}: reading {path.suffix or 'this'} files needs afmformats: "
            "pip install 'sbhl-jax[afm]'"
        ) from err

    # afmformats logs a full traceback for every file it cannot read (logger.exception)
    # before raising: the error below says it in one line instead
    log = logging.getLogger("afmformats")
    level = log.level
    log.setLevel(logging.CRITICAL + 1)
    try:
        # afmformats signals unreadable files with exceptions derived from BaseException (not
        # Exception), which `except Exception` lets through: every one becomes our ValueError
        data = list(afmformats.load_data(path))
    except (KeyboardInterrupt, SystemExit, GeneratorExit):
        raise
    except BaseException as err:  # noqa: BLE001 - see above
        text = str(err).strip().splitlines()
        raise ValueError(
            f"{path}: afmformats cannot read it: {type(err).__name__}"
            + (f": {text[0]}" if text else "")
        ) from None
    finally:
        log.setLevel(level)
    curves = []
    for k, fd in enumerate(data):
        retract = np.asarray(fd["segment"], dtype=bool)  # afmformats: 0 approach, 1 retract
        if not retract.any():
            raise ValueError(f"{path}: curve {k} has no retract segment")
        md = fd.metadata
        spring = md.get("spring constant")  # N/m
        speed = md.get("speed retract")  # m/s
        force_n = np.asarray(fd["force"], dtype=float)  # N, compressive (indentation) positive
        if "tip position" in fd.columns:
            separation = np.asarray(fd["tip position"], dtype=float)
        elif "height (measured)" in fd.columns and spring:
            # JPK's relation (the text exports satisfy it to 1e-10 m): separation =
            # measured height + deflection, deflection = F / k; origin fixed by `preprocess`
            separation = np.asarray(fd["height (measured)"], dtype=float) + force_n / spring
        else:
            raise ValueError(
                f"{path}: curve {k} has neither 'tip position' nor 'height (measured)' with a "
                f"spring constant; columns: {list(fd.columns)}"
            )
        curves.append(
            AFMCurve(
                extension=separation[retract] * M_TO_NM,
                force=-force_n[retract] * N_TO_PN,
                name=f"{path.stem}#{k}",
                source=str(path),
                speed=abs(float(speed)) * M_TO_NM if speed else None,
                spring_constant=float(spring) * N_PER_M_TO_PN_PER_NM if spring else None,
                metadata={"format": "afmformats", "index": k},
            )
        )
    return curves


def _load_file(path) -> list[AFMCurve]:
    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix in TEXT_SUFFIXES:
        if path.is_file() and path.stat().st_size == 0:
            raise ValueError(f"{path}: empty file")
        kind = "csv" if suffix == ".csv" else _sniff(path)
        if kind == "jpk":
            curves = [load_jpk(path)]
        elif kind == "csv":
            curves = [load_csv(path)]
        elif kind == "units":
            curves = [load_units_text(path)]
        else:
            curves = load_fodis(path)
    elif suffix == ".jpk-force":
        kind, curves = "jpk-force", [load_jpk_force(path)]
    else:
        kind, curves = "afmformats", _load_afmformats(path)
    return _check_magnitudes(curves, path, kind)


def curve_files(directory) -> list[pathlib.Path]:
    """The files of a directory `load_afm` reads (sorted, not recursing, no hidden files)."""
    return sorted(
        f
        for f in pathlib.Path(directory).iterdir()
        if f.is_file()
        and not f.name.startswith(".")
        and f.suffix.lower() in TEXT_SUFFIXES + VENDOR_SUFFIXES
    )


def load_afm(path: str | os.PathLike | Iterable, *, duplicates: str = "drop") -> list[AFMCurve]:
    """Curves from a file, a directory (its curve files, sorted, not recursing) or a list.

    Text files are told apart by content (JPK header, CSV header, else Fodis
    columns); other suffixes go through afmformats (extra `afm`). In a directory
    only files with a suffix of TEXT_SUFFIXES or VENDOR_SUFFIXES are read. One
    measurement saved twice (a JPK text export beside its `.jpk-force` file) is one
    curve, not two (`drop_duplicate_measurements`).

    Args:
        path: A file, a directory, or an iterable of files and directories.
        duplicates: What to do with a measurement read twice: "drop" (keep the first,
            warn naming both), "error" (ValueError naming both) or "keep".

    Returns:
        The `AFMCurve`s of every file, in order (a file may hold several).

    Raises:
        FileNotFoundError: a path does not exist.
        ValueError: a directory holds no curve files, a file is empty or cannot
            be read as a curve, a measurement is read twice with duplicates="error",
            or `duplicates` is none of its choices.
        ImportError: a vendor file needs afmformats, which is not installed.
    """
    if duplicates not in DUPLICATES:
        raise ValueError(f"load_afm: duplicates must be one of {DUPLICATES}, got {duplicates!r}")
    curves = _load_any(path)
    if duplicates == "keep":
        return curves
    kept, dropped = drop_duplicate_measurements(curves)
    for d in dropped:
        if duplicates == "error":
            raise ValueError(read_twice(d))
        warnings.warn(f"{read_twice(d)}: kept once", stacklevel=2)
    return kept


#: `load_afm(duplicates=...)`
DUPLICATES = ("drop", "error", "keep")

#: Two curves are one measurement when every sample agrees within these (a JPK text
#: export prints 8 digits: its samples differ from the .jpk-force file's by up to
#: 5e-4 nm and 1e-4 pN; two measurements differ by their noise, tens of pN).
SAME_MEASUREMENT_NM = 1e-2
SAME_MEASUREMENT_PN = 1e-2


def same_measurement(a: AFMCurve, b: AFMCurve) -> bool:
    """True when `a` and `b` are one measurement read from two files: the same number
    of samples, every extension within `SAME_MEASUREMENT_NM` and every force within
    `SAME_MEASUREMENT_PN`."""
    return (
        len(a) == len(b)
        and np.allclose(a.extension, b.extension, rtol=0.0, atol=SAME_MEASUREMENT_NM)
        and np.allclose(a.force, b.force, rtol=0.0, atol=SAME_MEASUREMENT_PN)
    )


def drop_duplicate_measurements(curves) -> tuple[list, list[dict]]:
    """(the curves with each measurement once, the first of its copies kept; one
    {"kept", "dropped"} of the sources (or names) for each copy left out)."""
    kept, dropped = [], []
    for c in curves:
        twin = next((k for k in kept if same_measurement(k, c)), None)
        if twin is None:
            kept.append(c)
        else:
            dropped.append({"kept": _where(twin), "dropped": _where(c)})
    return kept, dropped


def read_twice(duplicate: dict) -> str:
    """What one entry of `drop_duplicate_measurements` says, as a line for the user."""
    return f"{duplicate['dropped']} is the measurement of {duplicate['kept']}, read twice"


def _where(curve: AFMCurve) -> str:
    return f"{curve.name!r} ({curve.source})" if curve.source else repr(curve.name)


def _load_any(path) -> list[AFMCurve]:
    if isinstance(path, (str, os.PathLike)):
        p = pathlib.Path(path)
        if p.is_dir():
            files = curve_files(p)
            if not files:
                raise ValueError(f"{p}: directory holds no curve files")
            return [c for f in files for c in _load_file(f)]
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file or directory")
        return _load_file(p)
    return [c for item in path for c in _load_any(item)]
