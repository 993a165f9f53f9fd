"""The package's layers: every import inside `sbhl_jax` (at module level or inside a
function) runs down the layers, and no two modules import each other, directly or
through others."""

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "sbhl_jax"

#: what each layer may import besides itself; the base modules (params, outcome,
#: _validation, _version) may be imported by every layer and import only each other
MAY_IMPORT = {
    "base": set(),
    "polymer": {"base"},
    "chain": {"base", "polymer"},
    "runs": {"base", "polymer", "chain"},
    "study": {"base", "polymer", "chain", "runs"},
    "afm": {"base", "polymer"},
    "cli": {"base", "polymer", "chain", "runs", "study", "afm"},
}
#: the public face re-exports every layer; only the command line, on top, imports it
FACADE = {"sbhl_jax"}


def module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) >= 2 and parts[1] in MAY_IMPORT:
        return parts[1]
    return "base"


def imports(module: str, path: pathlib.Path, known) -> list:
    """(line, imported module) for every import of a package module in `path`."""
    is_package = path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base[: len(base) - node.level + (1 if is_package else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.append((node.lineno, sub if sub in known else target))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
    return [(line, t) for line, t in out if t == "sbhl_jax" or t.startswith("sbhl_jax.")]


def graph():
    known = modules()
    return known, {m: imports(m, p, known) for m, p in known.items()}


def test_every_import_is_a_module_of_the_package():
    known, edges = graph()
    bad = [
        f"{m}:{line} imports {t}"
        for m, es in edges.items()
        for line, t in es
        if t not in known and m not in FACADE
    ]
    assert not bad, "imports of names that are no module's home:\n" + "\n".join(bad)


def test_imports_run_down_the_layers():
    known, edges = graph()
    bad = []
    for m, es in edges.items():
        if m in FACADE:
            continue
        for line, t in es:
            if t in FACADE and layer(m) != "cli":
                bad.append(f"{m}:{line} imports the package face {t}")
            elif t not in FACADE and layer(t) != layer(m) and layer(t) not in MAY_IMPORT[layer(m)]:
                bad.append(f"{m}:{line} ({layer(m)}) imports {t} ({layer(t)})")
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_no_import_circle():
    known, edges = graph()
    deps = {m: {t for _, t in es if t in known and t != m} for m, es in edges.items()}
    for m in FACADE:
        deps.pop(m, None)
    # a module's package __init__ runs before it: importing a sibling through the
    # package is no circle, so package inits are left out of the graph's edges into them
    deps = {
        m: {t for t in ts if t not in FACADE and not m.startswith(t + ".")}
        for m, ts in deps.items()
    }
    state, stack, circles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(deps.get(m, ())):
            if state.get(t) == 1:
                circles.append(" -> ".join(stack[stack.index(t) :] + [t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(deps):
        if m not in state:
            visit(m)
    assert not circles, "import circles:\n" + "\n".join(circles)


@pytest.mark.parametrize("name", sorted(MAY_IMPORT))
def test_layer_exists(name):
    # a layer the rules name is a folder of the package (or the base modules)
    assert name == "base" or (PACKAGE / name / "__init__.py").exists()


#: a function's code (its docstring left out) may be longer than this only with a comment
#: `# long: <reason>` on its def line
MAX_FUNCTION_LINES = 100


def test_functions_do_one_job():
    long = []
    for m, path in modules().items():
        lines = path.read_text().splitlines()
        for node in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                first = node.body[0]
                if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                    n -= first.end_lineno - first.lineno + 1  # the docstring is no code
                if n > MAX_FUNCTION_LINES and "# long:" not in lines[node.lineno - 1]:
                    long.append(f"{m}.{node.name}: {n} lines (line {node.lineno})")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(long)
