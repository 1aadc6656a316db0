"""`ns-train ilov3splat` → `ns-eval` → resume, as a user runs them, on a small synthetic scene (CPU).

test_train_eval_resume is the suite's one training through the `ns-train` console script (its flags, the progress
log; the resume then goes through its entry point in this process); every other trained run of the tests is trained
in-process (tests/runs.py), and so is its ns-eval (the `ns-eval` console script runs in the benchmark's eval stages,
tests/test_benchmark.py). The bad-input checks call ns-train's entry point in this process (`runs.ns_train_console`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytestmark = pytest.mark.slow


def _ns(script: str, *args: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", f"nerfstudio.scripts.{script}", *args]
    # As a user runs them: no switch to unsafe checkpoint loading (the plugin registers what the loader needs).
    env = {k: v for k, v in os.environ.items() if k != "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"}
    result = subprocess.run(command, capture_output=True, text=True, check=False, env=env)
    assert result.returncode == 0, f"{' '.join(command)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def _train_args(scene: Path, output_dir: Path, iterations: int, *extra: str) -> list:
    """`ns-train` arguments of the e2e run (the tiny recipe's flags; `extra` before the dataparser)."""
    return [
        "ilov3splat",
        "--output-dir", str(output_dir),
        "--experiment-name", "e2e",
        "--timestamp", "run",
        "--max-num-iterations", str(iterations),
        "--steps-per-save", "10",
        "--vis", "tensorboard",
        "--pipeline.model.warmup-length", "5",
        "--pipeline.model.refine-every", "5",
        "--pipeline.model.semantic-start-step", "5",  # the joint model, not only RGB
        "--pipeline.model.language-field.grids.grids.0.log2-hashmap-size", "12",
        "--pipeline.model.language-field.grids.grids.1.log2-hashmap-size", "12",
        *extra,
        "nerfstudio-data", "--data", str(scene),
    ]  # fmt: skip


def _run_dir(output_dir: Path) -> Path:
    return output_dir / "e2e" / "ilov3splat" / "run"


def test_ns_train_lists_the_method_and_its_short_variant(monkeypatch, capsys) -> None:
    # ns-train's entry point in this process (its method discovery: the plugin's entry points)
    from nerfstudio.scripts.train import entrypoint

    monkeypatch.setenv("COLUMNS", "200")  # tyro's help table: no wrapped flag names
    for argv, expected in ((["--help"], ("ilov3splat", "ilov3splat-short")), (["ilov3splat", "--help"],
                                                                              ("rasterizer-backend",))):  # fmt: skip
        monkeypatch.setattr(sys, "argv", ["ns-train", *argv])
        with pytest.raises(SystemExit) as info:
            entrypoint()
        out = capsys.readouterr().out
        assert info.value.code == 0 and all(text in out for text in expected), out[-2000:]


def test_train_eval_resume(small_scene: Path, tmp_path: Path, monkeypatch) -> None:
    import runs

    _ns("train", *_train_args(small_scene, tmp_path, 20))  # the console script, in a process of its own
    run_dir = _run_dir(tmp_path)
    checkpoints = sorted((run_dir / "nerfstudio_models").glob("step-*.ckpt"))
    assert checkpoints and checkpoints[-1].name == "step-000000019.ckpt"

    # ns-eval in this process (its console script runs in the benchmark's eval stage, tests/test_benchmark.py)
    results = runs.ns_eval(run_dir / "config.yml", tmp_path / "eval.json")
    # 20 iterations at 1/4 resolution from the coloured point cloud reproduce the scene coarsely (an untrained
    # model, opacity 0.1 everywhere, scores below 9 dB here).
    assert results["psnr"] > 12.0
    assert "lpips" not in results  # no AlexNet weights offline: switched off, not reported as a number

    # Resume: nerfstudio continues at the saved step + 1 and runs --max-num-iterations more steps (20..29), with
    # the saved Gaussians (densification changed their count, so loading resizes the parameters).
    import ilov3splat_ns.ilov3splat_config  # noqa: F401  (the entry point registers the safe globals)

    state = torch.load(checkpoints[-1], map_location="cpu", weights_only=True)
    num_saved = state["pipeline"]["_model.gauss_params.means"].shape[0]
    # (ns-train's entry point in this process: its console script ran above; an interpreter less, ~14 s)
    monkeypatch.delenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", raising=False)  # the safe loader, as a user has it
    load_dir = ("--load-dir", str(run_dir / "nerfstudio_models"))
    assert runs.ns_train_console(*_train_args(small_scene, tmp_path / "resumed", 10, *load_dir)) == 0
    resumed = _run_dir(tmp_path / "resumed")
    names = sorted(p.name for p in (resumed / "nerfstudio_models").glob("step-*.ckpt"))
    assert names == ["step-000000029.ckpt"]  # 10 steps ending at 29: it started at 20
    # The progress log: a line per logged step (nerfstudio logs every 10 steps by default), end step included.
    first = [json.loads(line) for line in (run_dir / "progress.jsonl").read_text().splitlines()]
    again = [json.loads(line) for line in (resumed / "progress.jsonl").read_text().splitlines()]
    assert [(r["step"], r["end_step"]) for r in first] == [(0, 20), (10, 20)]
    assert [(r["step"], r["end_step"]) for r in again] == [(20, 30)]
    assert all(r["loss"] > 0 and r["iter_s"] > 0 for r in first + again)
    assert num_saved != 800  # the scene's 800 seed points: densification ran before the save


def test_missing_cache_is_one_line_error(tmp_path: Path, capsys) -> None:
    import runs

    from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, generate_scene

    scene = generate_scene(SyntheticSceneConfig(seed=1, num_views=12, width=32, height=24), tmp_path / "scene")
    code = runs.ns_train_console("ilov3splat", "--vis", "tensorboard", "--output-dir", tmp_path / "out",
                                 "nerfstudio-data", "--data", scene)  # fmt: skip
    out, err = capsys.readouterr()
    assert code == 2
    assert "Traceback" not in err + out
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: ") and "no semantic cache" in last and "ilov3splat-oracle-cache" in last
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").rglob("*.ckpt"))


def test_non_default_cache_flows_from_training_to_query(small_scene: Path, tmp_path: Path, capsys) -> None:
    """A cache in another folder with another CLIP width: the model sizes its heads from it, and the query and the
    evaluation find its text encoder from the run alone (no flags), although the scene's default folder holds a
    512-d cache of another seed that would give wrong answers."""
    import shutil

    import runs

    from ilov3splat_ns.evaluation.cli import EvalSelectionConfig, eval_selection
    from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache
    from ilov3splat_ns.query_cli import QueryConfig, run_query
    from ilov3splat_ns.trained_run import TrainedRun

    scene = tmp_path / "scene"
    shutil.copytree(small_scene, scene)
    build_oracle_cache(OracleCacheConfig(data=scene, cache_dir_name="alt_cache", clip_dim=48, dino_dim=6, seed=7))
    # An explicit width that contradicts the cache stops ns-train at setup with one line, before any step.
    capsys.readouterr()
    code = runs.ns_train_console("ilov3splat", "--vis", "tensorboard", "--output-dir", tmp_path / "bad",
                                 "--pipeline.datamanager.cache-dir-name", "alt_cache", "--pipeline.model.clip-dim",
                                 "512", "nerfstudio-data", "--data", scene)  # fmt: skip
    out, err = capsys.readouterr()
    assert code == 2 and "Traceback" not in err + out
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: --pipeline.model.clip-dim 512 contradicts the semantic cache alt_cache"), last
    assert not list((tmp_path / "bad").rglob("*.ckpt"))

    config = runs.train(runs.trainer_config(runs.TINY_ALT_CACHE, scene, tmp_path / "out", experiment="e2e"))
    run_dir = config.parent
    run = TrainedRun.load(config)
    assert run.semantics.cache_dir_name == "alt_cache" and run.semantics.clip_dim == 48
    assert run.semantics.text_encoder.setting("seed") == 7 and run.text_encoder().embedding_dim == 48
    assert run.decode_language(run.language_codes()[:3], 0.1).shape == (3, 48)

    capsys.readouterr()
    code = runs.console(run_query, QueryConfig, "--load-config", config, "--masks", "none", "red ball")
    assert code == 0, capsys.readouterr().err[-2000:]
    summary = json.loads((run_dir / "queries" / "summary.json").read_text())
    assert summary["text_encoder"].startswith("oracle text encoder") and "48-d" in summary["text_encoder"]
    capsys.readouterr()
    code = runs.console(eval_selection, EvalSelectionConfig, "--load-config", config)
    out, err = capsys.readouterr()
    assert code == 0, err[-2000:]
    assert "text selection: mIoU" in out
