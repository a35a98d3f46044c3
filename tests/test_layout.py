"""The architecture's rules, checked on the source (style.md, "Layers"): imports point one way
(service/ and workers/ stand on jobs/, which stands on prose/), no import cycle anywhere, no
function-local import of the project's own modules, runtime code in prose/ imports no
evaluation module, modules under 500 lines and functions under 60."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("prose", "jobs", "service", "workers")
#: Which top-level package may import which (besides itself).
ALLOWED = {"prose": set(), "jobs": {"prose"}, "service": {"jobs", "prose"}, "workers": {"jobs", "prose"}}
#: Evaluation code inside prose/: runtime modules must not import it.
EVALUATION = "prose.eval"
#: Tooling that may use evaluation code (it runs the benchmarks and the synthetic demo).
TOOLING = ("prose.cli",)
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 60


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


MODULES = modules()


def resolve(name: str) -> str | None:
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def imports(name: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported project module, line, inside a function) of every import in a module."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            nested = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef))
            targets: list[str] = []
            if isinstance(child, ast.Import):
                targets = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    parts = package.split(".")[: len(package.split(".")) - (child.level - 1)]
                    base = ".".join(parts + ([child.module] if child.module else []))
                targets = [f"{base}.{a.name}" for a in child.names] + [base]
            for target in targets:
                resolved = resolve(target)
                if resolved and resolved != name:
                    found.append((resolved, child.lineno, in_function))
            visit(child, nested)

    visit(tree, False)
    return found


GRAPH = {name: imports(name, path) for name, path in MODULES.items()}


def cycles() -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in {t for t, _, _ in GRAPH[v]}:
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            connect(v)
    return out


def test_no_import_cycle():
    assert cycles() == []


def test_layers_point_one_way():
    wrong = [
        f"{name} imports {target} (line {line})"
        for name, edges in GRAPH.items()
        for target, line, _ in edges
        if target.split(".")[0] != name.split(".")[0] and target.split(".")[0] not in ALLOWED[name.split(".")[0]]
    ]
    assert wrong == []


def test_runtime_code_imports_no_evaluation_module():
    wrong = [
        f"{name} imports {target} (line {line})"
        for name, edges in GRAPH.items()
        for target, line, _ in edges
        if name.startswith("prose.")
        and not name.startswith(EVALUATION)
        and name not in TOOLING
        and target.startswith(EVALUATION)
    ]
    assert wrong == []


def test_no_function_local_import_of_the_project():
    local = [
        f"{name}:{line} imports {target}" for name, edges in GRAPH.items() for target, line, inside in edges if inside
    ]
    assert local == []


@pytest.mark.parametrize("tree", [*PACKAGES, "tests", "bench", "scripts"])
def test_modules_and_functions_are_short(tree):
    long_modules, long_functions = [], []
    for path in sorted((ROOT / tree).rglob("*.py")):
        source = path.read_text()
        if source.count("\n") > MAX_MODULE_LINES:
            long_modules.append(f"{path.relative_to(ROOT)}: {source.count(chr(10))} lines")
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION_LINES:
                    long_functions.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {length} lines")
    assert long_modules == [] and long_functions == []
