"""Facts about the code's layout that anyone can check from the sources: no import cycle, commands
that are siblings, modules of a readable size, one definition of the shared constants."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("motion_rvq", "datamodules")
COMMANDS = ("train", "eval", "tokenize", "summarize", "render", "prepare")
MAX_LINES = 450


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def sources() -> dict[str, Path]:
    return {module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules `path` imports, at module level or inside functions."""
    found = set()
    package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            names = [f"{base}.{alias.name}" for alias in node.names] + [base]
        else:
            continue
        for name in names:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name and name != module_name(path):
                found.add(name)
    return found


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    modules = sources()
    return {name: imports(path, modules) for name, path in modules.items()}


def test_no_import_cycle(graph):
    assert cycles(graph) == []


def test_no_command_imports_another(graph):
    commands = {f"motion_rvq.cli.{c}" for c in COMMANDS}
    offenders = {
        name: sorted(graph[name] & commands)
        for name in graph
        if name.startswith("motion_rvq.cli.") and graph[name] & commands
    }
    assert offenders == {}


def test_every_command_is_a_module_of_the_commands_folder():
    assert all((ROOT / "motion_rvq" / "cli" / f"{c}.py").is_file() for c in COMMANDS)


def test_modules_are_at_most_450_lines_outside_the_model():
    long = {
        str(path.relative_to(ROOT)): n
        for path in sources().values()
        if "model" not in path.relative_to(ROOT).parts
        and (n := len(path.read_text().splitlines())) > MAX_LINES
    }
    assert long == {}


def string_constants(value: str) -> list[str]:
    """Where `value` is written as a string literal in the code (docstrings aside)."""
    places = []
    for name, path in sources().items():
        tree = ast.parse(path.read_text())
        docstrings = {
            id(node.body[0].value)
            for node in ast.walk(tree)
            if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and node.body
            and isinstance(node.body[0], ast.Expr)
            and isinstance(node.body[0].value, ast.Constant)
        }
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and node.value == value and id(node) not in docstrings:
                places.append(f"{name}:{node.lineno}")
    return places


@pytest.mark.parametrize("literal", ["last.ckpt", "previous.ckpt", "config.yaml"])
def test_file_names_are_spelled_once(literal):
    assert len(string_constants(literal)) == 1, string_constants(literal)


def test_the_protocol_unit_is_defined_once():
    definitions = [
        f"{name}:{node.lineno}"
        for name, path in sources().items()
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.Assign)
        and any(isinstance(t, ast.Name) and t.id == "UNIT" for t in node.targets)
    ]
    assert len(definitions) == 1, definitions


def test_the_readme_layout_names_every_module():
    """Every module of motion_rvq/ and datamodules/ (model/ and features/ as folders) is named in
    the README's Layout section, and every .py name there exists."""
    readme = (ROOT / "README.md").read_text()
    layout = readme.split("## Layout", 1)[1].split("```", 2)[1]
    named = set(re.findall(r"[\w]+\.py", layout))
    modules = {
        path.name
        for path in sources().values()
        if path.name != "__init__.py" and not {"model", "features"} & set(path.relative_to(ROOT).parts)
    }
    assert modules - named == set()
    assert named - modules - {"main_job.py", "test_readme.py"} == set()
    assert all(
        f"{folder}/" in layout for folder in ("model", "features", "config", "training", "runs", "cli")
    )
