"""The run folder of every command that writes one (`--out`), written once for all of them.

A run goes through the same steps whatever its kind:

1. `RunFolder.checked`, before any work (before a config is built, a curve loaded, a
   program compiled): the path must be a folder that can be written (or created), and an
   existing folder must be empty unless `--overwrite` (or `--resume`) says what to do with
   what it holds. A refusal is a `CLIError`: one line, exit status 2, nothing written.
2. `RunFolder.prepare`, once the config and its fingerprint are known: `--resume` must find
   a run of the same kind and config; `--overwrite` removes what a run wrote (`RUN_FILES`)
   and nothing else.
3. `RunFolder.open`: the resolved config and a "running" run.json.
4. `RunFolder.recording` around the work: Ctrl-C marks run.json "interrupted", any other
   failure "failed" with the reason (`RunFailed`, exit status 1).
5. `RunFolder.finish`: run.json "complete" (or the status given).

Progress and messages on stderr (`log`, `warn`, `progress_line`) are here too.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import pathlib
import shutil
import sys
import time

from ..runs import runfile
from ..study import rundir
from .common import CLIError, RunFailed, first_line, version

#: What a run writes into its folder: `--overwrite` removes these names only, so that --out
#: may be a folder that holds other things too.
RUN_FILES = (
    *("run.json", "config.toml", "results.npz", "metrics.json", "sweep.csv", "*.png"),
    *("checkpoint", "values"),
)


def out_dir(args, kind: str) -> pathlib.Path:
    """--out, or runs/KIND-<time> when not given."""
    if args.out:
        return pathlib.Path(args.out)
    return pathlib.Path("runs") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}"


def check_writable(out: pathlib.Path) -> None:
    """Refuse an `out` that cannot become a folder of results: a file, a path below a file,
    or a folder (or its nearest existing parent) this process may not write into."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"--out {out}: exists and is a file; give a folder path")
    base = out
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise CLIError(f"--out {out}: {base} is a file, not a folder; give a folder path")
    if not os.access(base, os.W_OK | os.X_OK):
        where = "the folder is" if base == out else f"{base}, where it would be created, is"
        raise CLIError(f"--out {out}: {where} not writable; give a folder you can write to")


def check_out(out: pathlib.Path, args, *, describe_run: bool = True) -> None:
    """`check_writable`, and an existing folder must be empty unless --overwrite or --resume
    was given. With `describe_run`, a folder holding a run.json says which run it holds and
    how to go on (resume it, replace it)."""
    check_writable(out)
    if not out.is_dir() or args.overwrite or getattr(args, "resume", False):
        return
    names = sorted(p.name for p in out.iterdir())
    if not names:
        return
    if describe_run and (out / "run.json").exists():
        raise CLIError(f"{out} already holds {_what_run(out, args)}, or choose another --out")
    raise CLIError(
        f"{out} is not empty (it holds {', '.join(names[:4])}{', ...' if len(names) > 4 else ''}"
        "); pass --overwrite to replace what a run wrote there, or choose another --out"
    )


def _what_run(out: pathlib.Path, args) -> str:
    try:
        old = rundir.read_json(out / "run.json")
    except ValueError:  # not JSON: still somebody's run.json, kept
        old = {}
    status = old.get("status")
    if status == "failed":
        return f"a failed run ({old.get('error')}); pass --overwrite to replace it"
    if status == "complete" or not hasattr(args, "resume"):
        return f"a {status} run; pass --overwrite to replace it"
    # running (or killed) and interrupted runs of simulate and sweep continue
    return "a run; pass --resume to continue it, --overwrite to replace it"


def clear(out: pathlib.Path, names=RUN_FILES) -> None:
    """Remove what a run wrote into `out` (the glob patterns `names`), nothing else."""
    for name in names:
        for path in out.glob(name):
            shutil.rmtree(path) if path.is_dir() else path.unlink()


@dataclasses.dataclass
class RunFolder:
    """The run folder `out` of one `sbhl KIND` call and its run.json (`info`)."""

    out: pathlib.Path
    args: argparse.Namespace
    kind: str
    info: dict = dataclasses.field(default_factory=dict)

    @classmethod
    def checked(cls, args, kind: str, *, describe_run: bool = True) -> RunFolder:
        """--out (or its default), refused now if it cannot take this run (`check_out`)."""
        out = out_dir(args, kind)
        check_out(out, args, describe_run=describe_run)
        return cls(out, args, kind)

    def prepare(self, fingerprint: str, config_toml: str, spec: dict) -> dict | None:
        """--resume: the run.json of the run to continue, refused unless it is a run of this
        kind and config that can go on. --overwrite: what a run wrote is removed. None
        unless resuming."""
        if getattr(self.args, "resume", False):
            return self._resumable(fingerprint, config_toml, spec)
        if self.args.overwrite:
            clear(self.out)
        return None

    def _resumable(self, fingerprint: str, config_toml: str, spec: dict) -> dict:
        out, kind = self.out, self.kind
        info_path = out / "run.json"
        if not info_path.exists():
            raise CLIError(f"--resume: {out} holds no run (no run.json); start it without --resume")
        old = rundir.read_json(info_path)
        if old.get("kind") != kind:
            raise CLIError(f"--resume: {out} holds a {old.get('kind')} run, not a {kind} run")
        if old.get("status") == "failed":
            raise CLIError(
                f"--resume: the run in {out} failed ({old.get('error')}); resumed, it would fail "
                "the same way: change the config and pass --overwrite"
            )
        if old.get("fingerprint") != fingerprint:
            why = []
            if old.get("package_version") != version():
                why.append(f"package version {old.get('package_version')} -> {version()}")
            why += runfile.diff((out / "config.toml").read_text(), config_toml)
            why += [f"{k}: {old.get(k)} -> {v}" for k, v in spec.items() if old.get(k) != v]
            raise CLIError(
                f"--resume: {out} was run with another config, so its checkpoint cannot continue "
                "this one: " + ("; ".join(why) or "fingerprint differs")
            )
        return old

    def open(self, argv, fingerprint: str, config_toml: str, old, fields: dict) -> dict:
        """Write the resolved config and a "running" run.json (after `prepare`); `fields` are
        the kind's own run.json entries, `old` the resumed run's run.json. Returns run.json."""
        self.out.mkdir(parents=True, exist_ok=True)
        rundir.write_atomic(self.out / "config.toml", config_toml)
        self.info = {
            "kind": self.kind,
            "preset": self.args.preset,
            **fields,
            "fingerprint": fingerprint,
            "status": "running",
            **rundir.provenance(argv),
            "timings": (old or {}).get("timings", {}),
        }
        self.save()
        return self.info

    def save(self) -> None:
        rundir.write_json(self.out / "run.json", self.info)

    def finish(self, status: str = "complete") -> None:
        self.info["status"] = status
        self.info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
        self.save()

    @contextlib.contextmanager
    def recording(self, *, resumable: bool, advice: str):
        """Around the work: Ctrl-C marks the run "interrupted", any failure "failed"."""
        try:
            yield self.info
        except KeyboardInterrupt:
            self.interrupted(resumable)
        except Exception as err:  # noqa: BLE001 - any failure of the run is reported, not traced
            self.fail(err, advice)

    def fail(self, err: BaseException, advice: str):
        """Mark the run failed, with the reason, and raise RunFailed (exit status 1)."""
        reason = f"{type(err).__name__}: {first_line(err)}"
        self.info["error"] = reason
        self.finish("failed")
        raise RunFailed(f"the run failed: {reason}; {self.out}/run.json says so. {advice}") from err

    def interrupted(self, resumable: bool):
        self.finish("interrupted")
        then = "the same command with --resume continues it" if resumable else "run it again"
        raise KeyboardInterrupt(f"interrupted; {self.out}/run.json says so: {then}")


# ---------------------------------------------------------------------------- messages


def stderr(msg: str) -> None:
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


def log(args, msg: str) -> None:
    """A progress message on stderr, unless --quiet."""
    if not getattr(args, "quiet", False):
        stderr(msg)


def warn(args, msg: str) -> None:
    stderr(f"sbhl {args.command}: warning: {msg}")


def bar(frac: float, width: int = 30) -> str:
    return (
        "[" + "#" * int(width * min(max(frac, 0.0), 1.0)) + " " * (width - int(width * frac)) + "]"
    )


def progress_line(args, text: str, end: bool = False) -> None:
    """One progress line, redrawn in place (\\r) on a terminal, one line per update elsewhere."""
    if getattr(args, "quiet", False):
        return
    tty = sys.stderr.isatty()
    sys.stderr.write(("\r" + text + ("\n" if end else "")) if tty else text + "\n")
    sys.stderr.flush()
