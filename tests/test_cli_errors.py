"""Every console script's bad-input path: one line `error: ...` naming the file or flag, exit status 2, no traceback.

The entry points run in-process (as the console scripts call them), with sys.argv set as a user would type it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable, List

import pytest

from ilov3splat_ns.utils.cli import EXIT_BAD_INPUT


def _fails_with_one_line(entrypoint: Callable[[], None], argv: List[str], monkeypatch, capsys) -> str:
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exit_info:
        entrypoint()
    assert exit_info.value.code == EXIT_BAD_INPUT
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and err.count("\n") == 0 and err.startswith("error: "), err
    return err


def test_synthetic_refuses_a_folder_in_use(tmp_path: Path, monkeypatch, capsys) -> None:
    from ilov3splat_ns.synthetic.scene import entrypoint

    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "notes.txt").write_text("mine")
    err = _fails_with_one_line(
        lambda: entrypoint(None), ["ilov3splat-synthetic", "--output-dir", str(tmp_path / "scene")], monkeypatch, capsys
    )
    assert str(tmp_path / "scene") in err
    assert (tmp_path / "scene" / "notes.txt").read_text() == "mine"


def test_demo_output_folder_that_is_a_file(tmp_path: Path, monkeypatch, capsys) -> None:
    from ilov3splat_ns.demo import entrypoint

    (tmp_path / "out").write_text("a file, not a folder")
    err = _fails_with_one_line(
        entrypoint, ["ilov3splat-demo", "--output-dir", str(tmp_path / "out")], monkeypatch, capsys
    )
    assert str(tmp_path / "out") in err and "choose another path" in err


@pytest.mark.parametrize("script", ["query", "eval_instances", "eval_selection"])
def test_query_tools_without_a_run(script: str, tmp_path: Path, monkeypatch, capsys) -> None:
    from ilov3splat_ns import query_cli
    from ilov3splat_ns.evaluation import cli as evaluation_cli

    entrypoint = getattr(query_cli if script == "query" else evaluation_cli, f"{script}_entrypoint")
    argv = [f"ilov3splat-{script.replace('_', '-')}", "--load-config", str(tmp_path / "nope" / "config.yml")]
    if script == "query":
        argv.append("red ball")
    err = _fails_with_one_line(entrypoint, argv, monkeypatch, capsys)
    assert f"--load-config {tmp_path / 'nope' / 'config.yml'}: no such file" in err


def test_query_refuses_a_non_finite_threshold(tmp_path: Path, monkeypatch, capsys) -> None:
    from ilov3splat_ns.query_cli import query_entrypoint

    argv = ["ilov3splat-query", "--load-config", str(tmp_path / "config.yml"), "--threshold", "nan", "mug"]
    err = _fails_with_one_line(query_entrypoint, argv, monkeypatch, capsys)
    assert "--threshold nan: must be a finite number" in err


def test_query_refuses_a_splatfacto_run_before_loading_it(tmp_path: Path, monkeypatch, capsys) -> None:
    from ilov3splat_ns.query_cli import query_entrypoint

    run = tmp_path / "run"
    (run / "nerfstudio_models").mkdir(parents=True)
    (run / "nerfstudio_models" / "step-000000009.ckpt").write_bytes(b"")
    (run / "config.yml").write_text(
        "!!python/object:nerfstudio.engine.trainer.TrainerConfig\nmethod_name: splatfacto\n"
    )
    err = _fails_with_one_line(query_entrypoint, ["ilov3splat-query", "--load-config", str(run / "config.yml"), "mug"],
                               monkeypatch, capsys)  # fmt: skip
    assert "a 'splatfacto' run has no instance or language features" in err


def test_oracle_cache_without_ground_truth(tmp_path: Path, monkeypatch, capsys) -> None:
    from ilov3splat_ns.preprocess.oracle import entrypoint

    err = _fails_with_one_line(entrypoint, ["ilov3splat-oracle-cache", "--data", str(tmp_path)], monkeypatch, capsys)
    assert "instances.json" in err


def test_preprocess_on_a_missing_scene(tmp_path: Path, monkeypatch, capsys) -> None:
    from ilov3splat_ns.preprocess.cli import entrypoint

    err = _fails_with_one_line(
        lambda: entrypoint(["--data", str(tmp_path / "missing"), "--no-progress"]),
        ["ilov3splat-preprocess"],
        monkeypatch,
        capsys,
    )
    assert str(tmp_path / "missing") in err


def test_unknown_flag_is_tyros_usage_error(monkeypatch, capsys) -> None:
    from ilov3splat_ns.query_cli import query_entrypoint

    monkeypatch.setattr(sys, "argv", ["ilov3splat-query", "--no-such-flag", "1"])
    with pytest.raises(SystemExit) as exit_info:
        query_entrypoint()
    assert exit_info.value.code == 2
    assert "--no-such-flag" in capsys.readouterr().err
