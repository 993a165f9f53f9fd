"""The README's Python examples run as written (at the sizes they are written at).

Each ```python block of README.md is executed as a script of its own (`__name__` is
"__main__", so examples behind the worker-process guard run too), in a fresh
namespace, from the repository root. The examples are written small enough for a CPU
(a pull of 100 polymers, a 10-block chain, a fit of 6 synthetic curves).
"""

import re
import runpy
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def python_blocks(path):
    """The ```python fenced blocks of a markdown file, with their first line numbers."""
    text = path.read_text(encoding="utf-8")
    blocks = []
    for m in re.finditer(r"^```python\n(.*?)^```", text, flags=re.S | re.M):
        line = text.count("\n", 0, m.start()) + 2
        blocks.append((line, m.group(1)))
    return blocks


BLOCKS = python_blocks(README)


def test_readme_has_examples():
    assert len(BLOCKS) >= 3


def test_examples_that_start_workers_are_guarded():
    for line, code in BLOCKS:
        if "simulate_ensemble" in code or "iter_runs" in code:
            assert 'if __name__ == "__main__":' in code, f"README.md:{line}: no __main__ guard"


@pytest.mark.slow
@pytest.mark.parametrize("line,code", BLOCKS, ids=[f"README.md:{line}" for line, _ in BLOCKS])
def test_readme_example_runs(line, code, tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    script = tmp_path / f"readme_{line}.py"
    script.write_text(code, encoding="utf-8")
    runpy.run_path(str(script), run_name="__main__")
