"""The import rules of docs/architecture.md, checked on the source: every module imports only what the owner table
allows, the table is a layering (no cycle, nothing upward), low-level folders stay free of nerfstudio, the model
loads no viewer or query code, consumers read runs only through TrainedRun, and no user-facing message names a
source file."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Dict, Iterator, Set, Tuple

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


DOC = PACKAGE.parent / "docs" / "architecture.md"
ROOT = "ilov3splat_ns"


def _unit(module: str) -> str:
    """The package (or top-level module) of the table a module belongs to: ilov3splat_ns.query.relevancy -> query."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ROOT


def _table() -> Dict[str, Set[str]]:
    """docs/architecture.md's owner table: {package: the packages it may import}."""
    text = DOC.read_text(encoding="utf8")
    section = text[text.index("## Who owns what") :]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    table = {}
    for row in rows:
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        table[cells[0].strip("`")] = set(re.findall(r"`([a-z_0-9]+)`", cells[2]))
    return table


def _module(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _source_units() -> Set[str]:
    return {_unit(_module(path)) for path in PACKAGE.rglob("*.py")} - {ROOT}


def test_the_table_names_every_package_and_has_no_cycle() -> None:
    table = _table()
    assert set(table) == _source_units(), set(table) ^ _source_units()
    for allowed in table.values():
        assert allowed <= set(table), allowed - set(table)
    # A topological order exists (Kahn): the table is a layering, so an allowed import is never upward.
    remaining = dict(table)
    while remaining:
        ready = [unit for unit, allowed in remaining.items() if not allowed & set(remaining) - {unit}]
        assert ready, f"cycle among {sorted(remaining)}"
        for unit in ready:
            del remaining[unit]
    assert not any(unit in allowed for unit, allowed in table.items())


def test_every_import_is_allowed_by_the_table() -> None:
    # Imports inside functions count too: a lazy import upward is still upward.
    table = _table()
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        unit = _unit(_module(path))
        for name in _imports(path):
            if name.startswith(ROOT + ".") and _unit(name) != unit and unit != ROOT:
                if _unit(name) not in table[unit]:
                    bad.append(f"{path.relative_to(PACKAGE)}: {name}")
    assert not bad, f"imports outside docs/architecture.md's table: {bad}"


LOW_LEVEL = {
    "formats": ("ilov3splat_ns.errors", "ilov3splat_ns.utils", "ilov3splat_ns.encoders.base", "ilov3splat_ns.formats"),
    "encoders": ("ilov3splat_ns.errors", "ilov3splat_ns.utils", "ilov3splat_ns.encoders"),
    "utils": ("ilov3splat_ns.errors", "ilov3splat_ns.utils"),
    "clustering": ("ilov3splat_ns.errors", "ilov3splat_ns.utils", "ilov3splat_ns.clustering"),
}


@pytest.mark.parametrize("folder", sorted(LOW_LEVEL))
def test_low_level_folders_import_no_nerfstudio_and_only_their_modules(folder: str) -> None:
    bad = []
    for path in _modules(folder):
        for name in _imports(path, module_level=True):
            if name.startswith("nerfstudio"):
                bad.append(f"{path.name}: {name}")
        for name in _imports(path):
            if name.startswith("ilov3splat_ns") and not name.startswith(LOW_LEVEL[folder]):
                bad.append(f"{path.name}: {name}")
    assert not bad, f"{folder}/ imports outside its layer: {bad}"


@pytest.mark.slow
def test_a_fresh_interpreter_model_import_loads_no_viewer_nor_query_and_nothing_warns() -> None:
    """One fresh interpreter (each costs ~9 s of imports), warnings on (`-W default`): what importing
    `ilov3splat_ns.ilov3splat_model` itself loads of this package (no viewer, query, run reader or evaluation); then
    the plugin's import (as nerfstudio does) and `ilov3splat-query --help`, which print no FutureWarning of ours and
    no CUDA notice on a CPU machine."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONWARNINGS", "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD")}
    code = ("import sys, ilov3splat_ns.ilov3splat_model\n"
            "print(sorted(m for m in sys.modules if m.startswith('ilov3splat_ns.')), flush=True)\n"
            "import ilov3splat_ns.ilov3splat_config, torch.utils.cpp_extension\n"
            "sys.argv = ['ilov3splat-query', '--help']\n"
            "from ilov3splat_ns.query_cli import query_entrypoint\nquery_entrypoint()")  # fmt: skip
    result = subprocess.run([sys.executable, "-W", "default", "-c", code], capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stderr[-2000:]
    loaded_line, usage = result.stdout.split("\n", 1)
    loaded = ast.literal_eval(loaded_line)
    assert "ilov3splat_ns.ilov3splat_model" in loaded
    forbidden = ("ilov3splat_ns.viewer", "ilov3splat_ns.query", "ilov3splat_ns.trained_run", "ilov3splat_ns.evaluation")
    assert not [m for m in loaded if m.startswith(forbidden)], loaded
    assert "usage: ilov3splat-query" in usage and "--load-config" in usage
    assert "FutureWarning" not in result.stderr and "No CUDA runtime" not in result.stderr, result.stderr[-2000:]


def test_the_benchmark_and_its_job_processes_import_no_torch() -> None:
    # Each --executor submitit job unpickles run_scene_stage (this import) and only waits on ns-train / ns-eval:
    # torch would cost it ~3 s of start-up per job (the selection settings live apart from the relevancy for this).
    code = ("import sys, ilov3splat_ns.evaluation.benchmark\n"
            "print(sorted(m for m in ('torch', 'nerfstudio') if m in sys.modules))")  # fmt: skip
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip().splitlines()[-1] == "[]"


def test_consumers_read_runs_only_through_trained_run() -> None:
    # Attribute names of the model's internals that queries, evaluation and export must not touch.
    internals = {"gauss_params", "semantic_heads", "language_decoder", "language_field", "render_channels"}
    found = []
    for path in [*_modules("query"), *_modules("editing"), *_modules("viewer"), *_modules("evaluation"),
                 PACKAGE / "query_cli.py"]:  # fmt: skip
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


def test_no_test_module_imports_another() -> None:
    """Shared test code lives in helper modules (runs.py, joint_models.py, ...), never in a test_*.py: importing
    one test module from another collects and runs its tests twice and hides where a helper lives."""
    tests = Path(__file__).resolve().parent
    test_modules = {path.stem for path in tests.glob("test_*.py")}
    offenders = {
        path.name: sorted(name for name in _imports(path) if name.split(".")[0] in test_modules)
        for path in sorted(tests.glob("*.py"))
    }
    assert not {name: found for name, found in offenders.items() if found}
