"""The Python examples of README.md and of the documentation pages run as written.

Each ```python block is executed as a script of its own (`__name__` is "__main__", so
examples behind the worker-process guard run too), in a fresh namespace and a fresh
working folder, with JAX in float32 as a fresh interpreter has it. The examples are
written small enough for a CPU (a pull of 100 polymers, 10-block chains, a fit of a few
curves); the paper-scale calls appear in their comments.

What a page's example reads is put where the page says it is, before the block runs:
- the AFM curves at ``../Fodis/Datasets/...`` (the layout of "Getting the data" in
  docs/afm.md), linked from the copy in ``../shared/data/afm``; such blocks skip when that
  copy is absent;
- a run folder that the page makes with an ``sbhl`` command shown on it, made by that
  command.
"""

import re
import runpy
import shlex
from pathlib import Path

import jax
import pytest
from conftest import AFM_DIR

from sbhl_jax.cli import main as sbhl

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]

#: Fodis' paths (docs/afm.md, "Getting the data") -> the shared copy's files.
FODIS = {
    "Datasets/TXT universal import files/104_CNGA1_selected.txt": "fodis/CNGA1_104_selected.txt",
    "Datasets/JPK example files/jpk-force": "fodis/jpk-force",
    "Datasets/Bruker example files/Bruker_extracted_file1.txt": "bruker/Bruker_extracted_file1.txt",
}

#: A run folder an example reads -> the command, shown on the same page, that makes it.
RUN_FOLDERS = {"runs/smoke": "sbhl simulate --preset smoke --seeds 4 --out runs/smoke"}


def python_blocks(path):
    """The ```python fenced blocks of a markdown file, with their first line numbers."""
    text = path.read_text(encoding="utf-8")
    blocks = []
    for m in re.finditer(r"^```python\n(.*?)^```", text, flags=re.S | re.M):
        line = text.count("\n", 0, m.start()) + 2
        blocks.append((line, m.group(1)))
    return blocks


BLOCKS = [
    (f"{page.relative_to(ROOT)}:{line}", page, code)
    for page in PAGES
    for line, code in python_blocks(page)
]


def test_pages_have_examples():
    readme = [where for where, page, _ in BLOCKS if page.name == "README.md"]
    assert len(readme) >= 3
    assert len(BLOCKS) >= len(readme) + 10


def test_examples_that_start_workers_are_guarded():
    for where, _, code in BLOCKS:
        if any(w in code for w in ("simulate_ensemble", "iter_runs", "LocalCluster")):
            assert 'if __name__ == "__main__":' in code, f"{where}: no __main__ guard"


def _lay_out_inputs(where, page, code, tmp_path):
    """Make what the block reads, beside and in the working folder `tmp_path / "work"`."""
    if "../Fodis/" in code:
        if not AFM_DIR.is_dir():
            pytest.skip(f"{where} reads the Fodis curves; no copy at {AFM_DIR}")
        for fodis, shared in FODIS.items():
            link = tmp_path / "Fodis" / fodis
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(AFM_DIR / shared)
    for folder, command in RUN_FOLDERS.items():
        if f'"{folder}"' in code:
            assert command in page.read_text(encoding="utf-8"), (
                f"{where}: `{command}` not on the page"
            )
            assert sbhl(shlex.split(command)[1:]) == 0  # in the test's working folder


@pytest.mark.slow
@pytest.mark.parametrize("where,page,code", BLOCKS, ids=[where for where, _, _ in BLOCKS])
def test_example_runs(where, page, code, tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    _lay_out_inputs(where, page, code, tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    script = work / "example.py"
    script.write_text(code, encoding="utf-8")
    # float32, as in a fresh interpreter: an example must turn on float64 itself
    jax.config.update("jax_enable_x64", False)
    try:
        runpy.run_path(str(script), run_name="__main__")
    finally:
        jax.config.update("jax_enable_x64", True)
