"""The notebooks run top to bottom at small sizes (SBHL_NOTEBOOK_SMALL=1).

Each notebook's code cells are executed in one namespace in a subprocess (no
Jupyter needed); the cells hold their own checks (asserts). The subprocess
shares the JAX compilation cache of the command-line tests, whose smoke runs
compile the same programs.
"""

import json
import pathlib
import subprocess
import sys

import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"


def execute(path):
    """Run the code cells of an .ipynb file in order, in one namespace."""
    cells = json.loads(pathlib.Path(path).read_text())["cells"]
    namespace = {"__name__": "__main__"}
    for i, cell in enumerate(cells):
        if cell["cell_type"] == "code":
            code = compile("".join(cell["source"]), f"{path} [cell {i}]", "exec")
            exec(code, namespace)


def _run_small(name, subprocess_env):
    path = NOTEBOOKS / f"{name}.ipynb"
    env = dict(subprocess_env, SBHL_NOTEBOOK_SMALL="1")
    p = subprocess.run(
        [sys.executable, __file__, str(path)], env=env, capture_output=True, text=True, timeout=300
    )
    assert p.returncode == 0, p.stderr[-3000:]


@pytest.mark.slow
@pytest.mark.parametrize(
    "name", ["01_polymer_constitutive", "02_crack_propagation", "03_fit_afm", "04_gradients"]
)
def test_notebook_runs_small(name, subprocess_env):
    # 03: 8 synthetic and 8 real curves, ~45 s on 2 cores, most of it compiling the fit
    _run_small(name, subprocess_env)


@pytest.mark.parametrize(
    "name", ["01_polymer_constitutive", "02_crack_propagation", "03_fit_afm", "04_gradients"]
)
def test_notebook_committed_without_outputs(name):
    cells = json.loads((NOTEBOOKS / f"{name}.ipynb").read_text())["cells"]
    code = [c for c in cells if c["cell_type"] == "code"]
    assert code and all(c["outputs"] == [] and c["execution_count"] is None for c in code)


if __name__ == "__main__":
    execute(sys.argv[1])
