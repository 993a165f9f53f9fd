"""Checkpoints of a chain run: the solver state after every chunk, so that a killed run resumes.

A checkpoint is a folder with `meta.json` (the run's fingerprint: resolved
config, key, package version; the phase and chunk counts) and one state file
per phase (`quasistatic.eqx`, `dynamic.eqx`, `equinox.tree_serialise_leaves`).
Every file is written to a temporary name and moved into place with
`os.replace`, so a kill at any moment leaves the previous complete state.
On resume the tables are rebuilt from the key (deterministic) and the saved
state is loaded into a template of the same structure: the continued run
takes the same steps as an uninterrupted one and gives identical arrays.
"""

from __future__ import annotations

import json
import os
import pathlib
import warnings

import equinox as eqx
import jax
import numpy as np

from .._version import __version__
from . import runfile

PHASES = ("quasistatic", "dynamic")


class CheckpointMismatch(ValueError):
    """The checkpoint folder holds the state of another run."""


def _atomic_write(path: pathlib.Path, write):
    tmp = path.with_name(path.name + ".tmp")
    # no fsync: a killed process leaves its written pages to the OS, and the rename is atomic;
    # only a power failure could lose the last chunk, at a cost of milliseconds per chunk
    with open(tmp, "wb") as fh:
        write(fh)
    os.replace(tmp, path)


def key_data(key) -> list[int]:
    """The raw bits of a PRNG key (old-style uint32 pair or new-style typed key)."""
    arr = jax.random.key_data(key) if jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return [int(x) for x in np.asarray(arr).ravel()]


class Checkpoint:
    """The checkpoint of one run in `directory` (created when missing).

    `open(config, key)` starts it: a folder holding another run's checkpoint
    raises `CheckpointMismatch` naming what differs; `fresh=True` discards it.

    Args:
        directory: The checkpoint folder (a path).
        fresh: Discard a checkpoint already in the folder when opened.

    Attributes:
        directory: The checkpoint folder (`pathlib.Path`).
        fresh: Whether `open` discards an existing checkpoint.
        chunks: Chunks saved so far per phase ("quasistatic", "dynamic").
        resumed: Per phase: whether `restore` loaded a saved state.
    """

    def __init__(self, directory, *, fresh: bool = False):
        self.directory = pathlib.Path(directory)
        self.fresh = fresh
        self.chunks = {p: 0 for p in PHASES}
        self.resumed = {p: False for p in PHASES}
        self._meta = None

    def _path(self, phase):
        return self.directory / f"{phase}.eqx"

    def open(self, config, key) -> Checkpoint:
        """Start the checkpoint of the run of `config` and `key`, creating the folder.

        Args:
            config: The run's resolved `ChainConfig`.
            key: The run's PRNG key.

        Returns:
            This checkpoint, its chunk counts those of a matching saved run (or zero).

        Raises:
            CheckpointMismatch: the folder holds another run's checkpoint (a different
                config, key or package version) and `fresh` is False.
        """

        config_toml = runfile.to_toml(config)
        kd = key_data(key)
        meta = {
            "fingerprint": runfile.fingerprint(config_toml, kd, __version__),
            "version": __version__,
            "key": kd,
            "config_toml": config_toml,
            "chunks": self.chunks,
        }
        self.directory.mkdir(parents=True, exist_ok=True)
        old_path = self.directory / "meta.json"
        if self.fresh:
            self.clear()
        elif old_path.exists():
            old = json.loads(old_path.read_text())
            if old["fingerprint"] != meta["fingerprint"]:
                raise CheckpointMismatch(
                    f"the checkpoint in {self.directory} belongs to another run: "
                    + "; ".join(_differences(old, meta))
                )
            self.chunks = dict(old["chunks"])
            meta["chunks"] = self.chunks
        self._meta = meta
        self._write_meta()
        return self

    def _write_meta(self):
        text = json.dumps(self._meta, indent=1).encode()
        _atomic_write(self.directory / "meta.json", lambda fh: fh.write(text))

    def restore(self, phase: str, template):
        """The saved state of `phase` loaded into `template`, or `template` if none was saved.

        Args:
            phase: "quasistatic" or "dynamic".
            template: A state of the same pytree structure to load the leaves into.

        Returns:
            The saved state, or `template` itself.
        """
        path = self._path(phase)
        if not path.exists():
            return template
        kept = []

        def load_or_keep(f, x):
            # a state saved before fields were appended to its class (`appended_leaves`)
            # ends early: those leaves keep the template's values
            here = f.tell()
            if not f.read(1):
                kept.append(x)
                return x
            f.seek(here)
            return eqx.default_deserialise_filter_spec(f, x)

        state = eqx.tree_deserialise_leaves(path, like=template, filter_spec=load_or_keep)
        if len(kept) > getattr(type(template), "appended_leaves", 0):
            raise CheckpointMismatch(
                f"{path} holds {len(jax.tree.leaves(template)) - len(kept)} of the "
                f"{len(jax.tree.leaves(template))} arrays of a {phase} state: it was written "
                "by another layout of the solver state; start afresh (fresh=True, or remove it)"
            )
        if kept:
            warnings.warn(
                f"{path} was written by an earlier layout of the {phase} state, without its "
                f"last {len(kept)} fields: the run resumes with them as at the phase's start "
                "(for the dynamic phase: no equilibrium steps taken yet, DynamicParams."
                "relax_transits), so its numbers from here may differ from the run's own",
                stacklevel=2,
            )
        self.resumed[phase] = True
        return state

    def saver(self, phase: str):
        """A function `save(state)` that writes `state` as the latest of `phase`.

        Args:
            phase: "quasistatic" or "dynamic".

        Returns:
            `save(state)`, which writes the state atomically and counts the chunk.
        """

        def save(state):
            state = jax.device_get(state)
            _atomic_write(self._path(phase), lambda fh: eqx.tree_serialise_leaves(fh, state))
            self.chunks[phase] += 1
            self._write_meta()

        return save

    def clear(self):
        """Remove the saved states (and meta.json) of this folder."""
        for p in PHASES:
            self._path(p).unlink(missing_ok=True)
        (self.directory / "meta.json").unlink(missing_ok=True)
        self.chunks = {p: 0 for p in PHASES}


def _differences(old: dict, new: dict) -> list[str]:

    out = []
    if old["version"] != new["version"]:
        out.append(f"package version {old['version']} -> {new['version']}")
    if old["key"] != new["key"]:
        out.append(f"PRNG key {old['key']} -> {new['key']} (another seed)")
    out += runfile.diff(old["config_toml"], new["config_toml"])
    return out or ["fingerprint differs"]


def open_checkpoint(checkpoint, config, key) -> Checkpoint:
    """A `Checkpoint`, or a folder path made into one, opened for this run."""
    if not isinstance(checkpoint, Checkpoint):
        checkpoint = Checkpoint(checkpoint)
    return checkpoint.open(config, key)
