"""The flat module paths of sbhl-jax 0.1 (`sbhl_jax.kinetics`, `sbhl_jax.simulate`, ...)
as aliases of the modules' homes in the layered packages, kept for one release.

`import sbhl_jax.kinetics` and `from sbhl_jax.simulate import simulate_ensemble` work
and warn (DeprecationWarning) with the new path; the aliases are removed in 0.3.
"""

from __future__ import annotations

import importlib
import sys
import types
import warnings

#: old module name -> the modules that now hold its names, searched in order
MOVED = {
    "wlc": ("polymer.wlc",),
    "kinetics": ("polymer.kinetics",),
    "population": ("polymer.population",),
    "protocol": ("polymer.protocol",),
    "step_control": ("polymer.step_control",),
    "pull": ("polymer.pull",),
    "fibril": ("chain.fibril",),
    "quasistatic": ("chain.quasistatic", "chain.layout", "chain.stepping"),
    "dynamic": ("chain.dynamic", "chain.stepping"),
    "simulate": ("runs.simulate", "runs.ensemble"),
    "parallel": ("runs.parallel", "runs.host"),
    "checkpoint": ("runs.checkpoint",),
    "runcache": ("runs.runcache",),
    "runfile": ("runs.runfile",),
    "rundir": ("study.rundir",),
    "metrics": ("study.metrics",),
    "cohesive": ("study.cohesive",),
    "plotting": ("study.plotting",),
}

#: names of the 0.1 `sbhl_jax.chain` module that now live in a submodule of the package
CHAIN_HOMES = ("chain.config", "chain.layout", "chain.equilibrium")

PACKAGE = __name__.rpartition(".")[0]


def warn_moved(old: str, new: str) -> None:
    warnings.warn(
        f"{old} has moved to {new}; the old path is removed in sbhl-jax 0.3",
        DeprecationWarning,
        stacklevel=3,
    )


def find(name: str, homes) -> tuple[str, object]:
    """(home, value) of the first of `homes` (module paths below the package) defining `name`."""
    for home in homes:
        module = importlib.import_module(f"{PACKAGE}.{home}")
        if hasattr(module, name):
            return home, getattr(module, name)
    raise AttributeError(name)


class Alias(types.ModuleType):
    """A 0.1 module path: its attributes are looked up in the modules that hold them now."""

    def __init__(self, old: str, homes: tuple):
        super().__init__(f"{PACKAGE}.{old}")
        self._homes = homes

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        try:
            home, value = find(name, self._homes)
        except AttributeError:
            raise AttributeError(
                f"module {self.__name__!r} has no attribute {name!r} "
                f"(its names moved to {', '.join(PACKAGE + '.' + h for h in self._homes)})"
            ) from None
        warn_moved(f"{self.__name__}.{name}", f"{PACKAGE}.{home}.{name}")
        return value


def install() -> None:
    """Register every old module path in `sys.modules` (no module is imported by this)."""
    for old, homes in MOVED.items():
        sys.modules.setdefault(f"{PACKAGE}.{old}", Alias(old, homes))


install()  # at import, before any module of the package that still uses an old path
