"""TOML run files: one table per parameter object, one key per field (units nm, pN, s).

A chain run file has the tables [fibril], [population], [polymer], [loading],
[solver], [dynamic] (the fields of `ChainConfig`) and the top-level keys
`thresholds`, `max_polymers_per_block`, `output_rows`. A pull run file has
[polymer], [population], [solver] and [pull] (`PullParams`). A file or a
`--set section.key=value` overrides a preset field by field; the values are
checked by the parameter classes themselves. `to_toml` writes a config back, so
the file a run leaves on disk rebuilds the same config.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import pathlib
import re

import equinox as eqx

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10 (the `tomli` dependency)
    import tomli as tomllib

from .._validation import check_choice, check_int, check_positive, show
from ..chain.config import ChainConfig, LoadingParams
from ..chain.fibril import FibrilParams
from ..params import THRESHOLD_MODES, DynamicParams, PolymerParams, PopulationParams, SolverParams


class ConfigError(ValueError):
    """A run file, preset or override that does not describe a valid config."""


class PullParams(eqx.Module):
    """A pulling experiment (paper Fig. 4-5): `n_polymers` pulled to a shared extension."""

    speed: float = 1000.0  # nm/s
    x_max: float = 300.0  # nm, end of a constant-speed pull
    n_polymers: int = eqx.field(default=1, static=True)
    waypoints: tuple = eqx.field(default=(), static=True)  # nm; non-empty: load_unload
    thresholds: str = eqx.field(default="deterministic", static=True)

    def __check_init__(self):
        check_positive("PullParams", "speed", self.speed)
        check_positive("PullParams", "x_max", self.x_max)
        check_choice("PullParams", "thresholds", self.thresholds, THRESHOLD_MODES)
        check_int("PullParams", "n_polymers", self.n_polymers, 1)
        # extensions from the start: a NaN or negative one would push the polymers through
        # the surface (or nowhere) and only fail, as NaN forces, deep in the run
        for i, x in enumerate(self.waypoints):
            if not (isinstance(x, int | float) and not isinstance(x, bool)):
                raise TypeError(f"PullParams.waypoints[{i}] must be a number, got {show(x)}")
            if not (math.isfinite(x) and x >= 0):
                raise ValueError(
                    f"PullParams.waypoints[{i}] must be finite and >= 0 nm, got {show(x)}"
                )
        for i in range(1, len(self.waypoints)):
            if self.waypoints[i] == self.waypoints[i - 1]:
                raise ValueError(
                    f"PullParams.waypoints[{i}] repeats waypoints[{i - 1}] ({show(self.waypoints[i])}): "
                    "consecutive waypoints must differ"
                )
        if self.waypoints and self.waypoints[0] == 0:
            raise ValueError("PullParams.waypoints[0] must be > 0 nm (the pull starts at 0)")


class PullConfig(eqx.Module):
    """Everything `sbhl pull` needs."""

    polymer: PolymerParams = eqx.field(default_factory=PolymerParams)
    population: PopulationParams = eqx.field(default_factory=lambda: PopulationParams(n_bonds=4))
    solver: SolverParams = eqx.field(default_factory=SolverParams)
    pull: PullParams = eqx.field(default_factory=PullParams)


CHAIN_SECTIONS = {
    "fibril": FibrilParams,
    "population": PopulationParams,
    "polymer": PolymerParams,
    "loading": LoadingParams,
    "solver": SolverParams,
    "dynamic": DynamicParams,
}
CHAIN_TOP = ("thresholds", "max_polymers_per_block", "output_rows")
PULL_SECTIONS = {
    "polymer": PolymerParams,
    "population": PopulationParams,
    "solver": SolverParams,
    "pull": PullParams,
}


def _smoke_chain():
    # 8 blocks of 20 nm at D = 2.5/nm: 50 polymers a block, N = 2; ~1 s after compile
    return ChainConfig(
        fibril=FibrilParams(n_blocks=8, length=160.0),
        population=PopulationParams(density=2.5, n_bonds=2),
    )


CHAIN_PRESETS = {
    "paper": ChainConfig,  # the paper's Fig. 6 case (SPEC 11), about a minute on 2 cores
    "smoke": _smoke_chain,
}
PULL_PRESETS = {
    "paper": PullConfig,  # one polymer, N = 4, at 10³ nm/s (paper Fig. 4)
    "smoke": lambda: PullConfig(pull=PullParams(n_polymers=10, x_max=250.0)),
}


def preset(kind: str, name: str):
    """The preset config `name` of `kind` ("simulate" or "pull")."""
    table = CHAIN_PRESETS if kind == "simulate" else PULL_PRESETS
    if name not in table:
        raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(table)}")
    return table[name]()


# ---------------------------------------------------------------------------- reading


def _sections(config):
    return CHAIN_SECTIONS if isinstance(config, ChainConfig) else PULL_SECTIONS


def _top_keys(config):
    return CHAIN_TOP if isinstance(config, ChainConfig) else ()


def _fields(cls):
    return {f.name: f.type for f in dataclasses.fields(cls)}


def _coerce(where: str, annotation: str, value):
    """A TOML value as the field's type: ints become floats for float fields."""
    kind = str(annotation)
    optional = "None" in kind
    if value is None and optional:
        return None
    if kind.startswith("bool"):
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where} must be true or false, got {value!r}")
    if kind.startswith("str"):
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where} must be a string, got {value!r}")
    if kind.startswith("tuple"):
        if isinstance(value, list | tuple) and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in value
        ):
            return tuple(float(v) for v in value)
        raise ConfigError(f"{where} must be a list of numbers, got {value!r}")
    if kind.startswith("int"):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where} must be an integer, got {value!r}")
    if kind.startswith("float"):
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{where} must be a number, got {value!r}")
    return value


def _section_values(obj) -> dict:
    """The fields of a parameter object that rebuild it (a solved ε_f is left to be solved)."""
    vals = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, FibrilParams) and _solved_failure_strain(obj):
        del vals["failure_strain_mineralized"]
    return vals


def _at_default(obj, f: dataclasses.Field) -> bool:
    """True when field `f` of `obj` holds its default value."""
    v = getattr(obj, f.name)
    return v == f.default if isinstance(v, str) else float(v) == float(f.default)


def _solved_failure_strain(fib: FibrilParams) -> bool:
    return float(fib.failure_strain_mineralized) == float(fib._solve_failure_strain())


def _line_of(text: str, section: str | None, key: str) -> int | None:
    """Line (1-based) of `key = ...` in table `section` of a TOML text, for messages."""
    current = None
    for i, line in enumerate(text.splitlines(), 1):
        head = re.match(r"\s*\[\s*([A-Za-z0-9_.-]+)\s*\]", line)
        if head:
            current = head.group(1)
        elif current == section and re.match(rf"\s*{re.escape(key)}\s*=", line):
            return i
    return None


def apply(config, table: dict, source: str = "overrides", text: str = ""):
    """`config` with the fields of a parsed TOML `table` replaced (checked on construction)."""
    sections, top = _sections(config), _top_keys(config)
    valid = ", ".join([f"[{s}]" for s in sections] + list(top))

    def at(section, key):
        line = _line_of(text, section, key) if text else None
        return f"{source}:{line}" if line else source

    changes = {}
    for name, value in table.items():
        if name in sections:
            if not isinstance(value, dict):
                raise ConfigError(f"{at(None, name)}: {name!r} must be a table [{name}]")
            cls = sections[name]
            fields = _fields(cls)
            vals = _section_values(getattr(config, name))
            for key, v in value.items():
                if key not in fields:
                    raise ConfigError(
                        f"{at(name, key)}: unknown key {key!r} in [{name}]; valid keys: "
                        + ", ".join(fields)
                    )
                vals[key] = _coerce(f"{at(name, key)}: {name}.{key}", fields[key], v)
            try:
                changes[name] = cls(**vals)
            except (ValueError, TypeError) as err:
                raise ConfigError(f"{source} [{name}]: {err}") from None
        elif name in top:
            fields = _fields(type(config))
            changes[name] = _coerce(f"{at(None, name)}: {name}", fields[name], value)
        else:
            raise ConfigError(f"{at(None, name)}: unknown section or key {name!r}; valid: {valid}")
    vals = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    vals.update(changes)
    try:
        return type(config)(**vals)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{source}: {err}") from None


def load_toml(path) -> dict:
    """(table, text) of a TOML file; a syntax error names the file and the line."""
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError(f"cannot read run file {path}: {err.strerror}") from None
    try:
        return tomllib.loads(text), text
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: TOML error: {err}") from None


def parse_value(text: str):
    """A command-line value as TOML (`5`, `2.5e-3`, `true`, `[1, 2]`), else a plain string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_set(item: str) -> dict:
    """`section.key=value` (or `key=value` for a top-level key) as a nested table."""
    name, sep, value = item.partition("=")
    if not sep or not name.strip():
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    if len(name.strip().split(".")) > 2:
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    return set_table(name, parse_value(value.strip()))


def set_table(name: str, value) -> dict:
    """`section.key` (or a top-level `key`) and its value as a nested table, as `apply`
    takes it."""
    parts = name.strip().split(".")
    return {parts[0]: {parts[1]: value}} if len(parts) == 2 else {parts[0]: value}


def build(kind: str, name: str = "paper", files=(), sets=()):
    """The config of a preset, then each run file, then each `--set`, in that order."""
    config = preset(kind, name)
    for f in files:
        table, text = load_toml(f)
        config = apply(config, table, str(f), text)
    for item in sets:
        config = apply(config, parse_set(item), f"--set {item}")
    return config


# ---------------------------------------------------------------------------- writing


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest repr: reads back to the same float
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return _toml_value(float(v))  # 0-d arrays


def _derived(config) -> dict:
    """Top-level keys equal to what `resolved()` would derive (written as comments)."""
    if not isinstance(config, ChainConfig):
        return {}
    base = ChainConfig(
        **{**_chain_values(config), "max_polymers_per_block": None, "output_rows": None}
    )
    r = base.resolved()
    return {
        k: getattr(r, k)
        for k in ("max_polymers_per_block", "output_rows")
        if getattr(config, k) in (None, getattr(r, k))
    }


def _chain_values(config):
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}


def to_toml(config, header: str = "") -> str:
    """A run file that rebuilds `config` (derived values appear as comments)."""
    lines = [f"# {h}" for h in header.splitlines()] if header else []
    derived = _derived(config)
    for key in _top_keys(config):
        v = getattr(config, key)
        if key in derived:
            lines.append(f"# {key} = {derived[key]}  (derived)")
        elif v is not None:
            lines.append(f"{key} = {_toml_value(v)}")
    for name in _sections(config):
        obj = getattr(config, name)
        lines += ["", f"[{name}]"]
        vals = _section_values(obj)
        for f in dataclasses.fields(obj):
            if f.metadata.get("omit_at_default") and _at_default(obj, f):
                continue  # a run file written before the field existed reads the same
            if f.name in vals:
                if vals[f.name] is not None:
                    lines.append(f"{f.name} = {_toml_value(vals[f.name])}")
            else:
                lines.append(
                    f"# {f.name} = {_toml_value(float(getattr(obj, f.name)))}  (solved from dissipation_ratio)"
                )
    return "\n".join(lines) + "\n"


def fingerprint(config_toml: str, key_data, version: str) -> str:
    """Hash of what decides a run's numbers: the resolved config, the key, the package version."""
    h = hashlib.sha256()
    h.update(config_toml.encode())
    h.update(repr([int(x) for x in key_data]).encode())
    h.update(version.encode())
    return h.hexdigest()[:16]


def diff(old_toml: str, new_toml: str) -> list[str]:
    """`section.key: old -> new` for every field two run files set differently."""

    def flat(text):
        out = {}
        for k, v in tomllib.loads(text).items():
            if isinstance(v, dict):
                out.update({f"{k}.{kk}": vv for kk, vv in v.items()})
            else:
                out[k] = v
        return out

    a, b = flat(old_toml), flat(new_toml)
    return [
        f"{k}: {a.get(k, '(unset)')!r} -> {b.get(k, '(unset)')!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k) != b.get(k) and not (_isnan(a.get(k)) and _isnan(b.get(k)))
    ]


def _isnan(v):
    return isinstance(v, float) and math.isnan(v)
