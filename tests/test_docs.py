"""The documentation site builds with `mkdocs build --strict`: no broken link, anchor or
API reference (mkdocs.yml, docs/). Needs the `docs` extra (`pip install -e ".[docs]"`)."""

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

MISSING = [
    name
    for name in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")
    if importlib.util.find_spec(name.split(".")[0]) is None
    or (name == "mkdocstrings_handlers.python" and importlib.util.find_spec(name) is None)
]


@pytest.mark.skipif(
    bool(MISSING),
    reason=f"documentation tools not installed ({', '.join(MISSING)}): pip install -e '.[docs]'",
)
def test_mkdocs_build_strict(tmp_path):
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    assert (tmp_path / "site" / "api" / "runs" / "index.html").exists()


def test_api_reference_names_every_export_and_each_exists():
    """Every name `sbhl_jax` exports has a reference entry (`::: sbhl_jax.NAME`), and every
    entry of the reference pages is an object that imports (without the docs tools)."""
    import importlib
    import re

    import sbhl_jax as sb

    entries = set()
    for page in (ROOT / "docs" / "api").glob("*.md"):
        entries |= set(re.findall(r"^::: ([\w.]+)", page.read_text(), re.M))
    exported = {
        m.group(1)
        for m in re.finditer(
            r"^from \S+ import (\w+) as \1$", (ROOT / "sbhl_jax" / "__init__.py").read_text(), re.M
        )
    } - {"__version__"}
    missing = sorted(n for n in exported if f"sbhl_jax.{n}" not in entries and n != "afm")
    assert not missing, f"exported names without an API reference entry: {missing}"
    assert hasattr(sb, "simulate") and "sbhl_jax.simulate" in entries
    for entry in sorted(entries):
        module, _, name = entry.rpartition(".")
        try:
            obj = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError):
            obj = importlib.import_module(entry)  # a module page
        assert obj is not None, entry


def test_the_afm_data_and_run_folder_pages_say_what_they_promise():
    import sbhl_jax.cli as cli

    afm = (ROOT / "docs" / "afm.md").read_text()
    assert "github.com/galvanetto/Fodis" in afm and "Apache License 2.0" in afm
    # the run-folder snippet defines `info` before it uses it
    assert (
        'info = rundir.read_json(DIR / "run.json")'
        in (ROOT / "docs" / "guides" / "cli.md").read_text()
    )
    assert "../shared/data/afm/*.csv" not in cli.EXAMPLES["fit"]
