"""The import rules of docs/architecture.md, checked on the source: formats and encoders stay free of producers and
nerfstudio, consumers read runs only through TrainedRun, and no user-facing message names a source file."""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Iterator, Tuple

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ilov3splat_ns"


def _imports(path: Path, module_level: bool = False) -> Iterator[str]:
    """Imported module names (only those at module level: an import inside a function runs when it is called)."""
    tree = ast.parse(path.read_text(encoding="utf8"))
    for node in tree.body if module_level else ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module


def _modules(folder: str) -> Iterator[Path]:
    yield from sorted((PACKAGE / folder).glob("*.py"))


ALLOWED = {
    "formats": ("ilov3splat_ns.errors", "ilov3splat_ns.utils", "ilov3splat_ns.encoders.base", "ilov3splat_ns.formats"),
    "encoders": ("ilov3splat_ns.errors", "ilov3splat_ns.utils", "ilov3splat_ns.encoders"),
    "utils": ("ilov3splat_ns.errors", "ilov3splat_ns.utils"),
}


@pytest.mark.parametrize("folder", sorted(ALLOWED))
def test_low_level_folders_import_only_what_docs_allow(folder: str) -> None:
    bad = []
    for path in _modules(folder):
        for name in _imports(path, module_level=True):
            if name.startswith("nerfstudio"):
                bad.append(f"{path.name}: {name}")
        for name in _imports(path):
            if name.startswith("ilov3splat_ns") and not name.startswith(ALLOWED[folder]):
                bad.append(f"{path.name}: {name}")
    assert not bad, f"{folder}/ imports outside its layer: {bad}"


def test_consumers_read_runs_only_through_trained_run() -> None:
    # Attribute names of the model's internals that queries, evaluation and export must not touch.
    internals = {"gauss_params", "semantic_heads", "language_decoder", "language_field", "render_channels"}
    found = []
    for path in _modules("query"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf8"))):
            if isinstance(node, ast.Attribute) and node.attr in internals:
                found.append(f"{path.name}:{node.lineno} .{node.attr}")
    assert not found, found


def _string_constants(path: Path) -> Iterator[Tuple[int, str]]:
    for node in ast.walk(ast.parse(path.read_text(encoding="utf8"))):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node.lineno, node.value


def test_messages_carry_no_source_paths() -> None:
    hits = [
        f"{path.relative_to(PACKAGE)}:{line}"
        for path in sorted(PACKAGE.rglob("*.py"))
        for line, text in _string_constants(path)
        if "ilov3splat_ns/" in text and ".py" in text
    ]
    assert not hits, hits


def test_only_runners_use_the_synthetic_generator() -> None:
    # Readers of ground truth use formats/ground_truth.py; only the demo and the benchmark runner generate scenes.
    users = sorted(
        str(path.relative_to(PACKAGE))
        for path in PACKAGE.rglob("*.py")
        if path.parent.name != "synthetic" and any(n.startswith("ilov3splat_ns.synthetic") for n in _imports(path))
    )
    assert users == ["demo.py", "evaluation/benchmark.py", "evaluation/scenes.py"], users


def test_every_console_script_goes_through_the_runner() -> None:
    import tomllib

    scripts = tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["project"]["scripts"]
    for name, target in scripts.items():
        module, function = target.split(":")
        source = (PACKAGE.parent / (module.replace(".", "/") + ".py")).read_text(encoding="utf8")
        tree = ast.parse(source)
        body = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == function)
        calls = {c.func.id for c in ast.walk(body) if isinstance(c, ast.Call) and isinstance(c.func, ast.Name)}
        assert calls & {"run_cli", "one_line_errors"}, f"{name} ({target}) does not use run_cli / one_line_errors"
