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
- Anything else through `afmformats` (optional extra `afm`).

Extensions are the separation the file stores (zero at the surface, as the
instrument defines it); `preprocess` moves the origin to the detected contact.
Malformed files raise ValueError naming the file and the line.
"""

from __future__ import annotations

import os
import pathlib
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
    with open(path, encoding="utf-8", errors="replace") as fh:
        return path, fh.read().splitlines()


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


def load_jpk(path) -> AFMCurve:
    """The retract segment of a JPK text export, tension positive, nm and pN.

    speed (nm/s) = relative-z-start / retract-scan-time (else the slope of the
    measured head height against time, kept in metadata either way);
    spring_constant (pN/nm) from the retract segment's `springConstant` (N/m).
    """
    path, lines = _read_lines(path)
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
    return AFMCurve(
        extension=data[:, i_x] * M_TO_NM,
        force=force,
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


def _sniff(path, lines_to_read=100):
    """'jpk', 'csv' or 'fodis' from a text file's first lines."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        head = [fh.readline() for _ in range(lines_to_read)]
    for line in head:
        s = line.strip()
        if s.startswith("# TEXT EXPORT") or s.startswith("# segmentIndex"):
            return "jpk"
        if not s or s.startswith("#"):
            continue
        return "csv" if s.split(",")[0].strip() == CSV_COLUMNS[0] else "fodis"
    return "jpk" if any(line.startswith("#") for line in head) else "fodis"


def _load_afmformats(path) -> list[AFMCurve]:
    try:
        import afmformats
    except ImportError as err:
        raise ImportError(
            f"{path}: reading {path.suffix or 'this'} files needs afmformats: "
            "pip install 'sbhl-jax[afm]'"
        ) from err
    curves = []
    for k, fd in enumerate(afmformats.load_data(path)):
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
    if path.suffix.lower() in TEXT_SUFFIXES:
        kind = "csv" if path.suffix.lower() == ".csv" else _sniff(path)
        if kind == "jpk":
            return [load_jpk(path)]
        if kind == "csv":
            return [load_csv(path)]
        return load_fodis(path)
    return _load_afmformats(path)


def load_afm(path: str | os.PathLike | Iterable) -> list[AFMCurve]:
    """Curves from a file, a directory (its curve files, sorted, not recursing) or a list.

    Text files are told apart by content (JPK header, CSV header, else Fodis
    columns); other suffixes go through afmformats (extra `afm`). In a directory
    only files with a suffix of TEXT_SUFFIXES or VENDOR_SUFFIXES are read.
    """
    if isinstance(path, (str, os.PathLike)):
        p = pathlib.Path(path)
        if p.is_dir():
            files = sorted(
                f
                for f in p.iterdir()
                if f.is_file()
                and not f.name.startswith(".")
                and f.suffix.lower() in TEXT_SUFFIXES + VENDOR_SUFFIXES
            )
            if not files:
                raise ValueError(f"{p}: directory holds no curve files")
            return [c for f in files for c in _load_file(f)]
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such file or directory")
        return _load_file(p)
    return [c for item in path for c in load_afm(item)]
