"""The per-scene configs/ and `ilov3splat-benchmark --suite synthetic` end to end (two scenes in parallel, then a
third through `--executor submitit`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ilov3splat_ns.evaluation.scenes import REPO_CONFIGS_DIR, SceneConfigError, load_scene_config, load_suite
from ilov3splat_ns.evaluation.tables import (
    LERF_SCENES,
    PAPER_TABLE1,
    SCANNET_SCENES,
    selection_table,
    suite_tables,
)


def test_every_config_loads() -> None:
    files = sorted(REPO_CONFIGS_DIR.rglob("*.yaml"))
    assert len(files) == 16  # 4 LERF-OVS + 10 ScanNet + the synthetic demo and its open-backdrop variant
    lerf, scannet, synthetic = (load_suite(s) for s in ("lerf-ovs", "scannet", "synthetic"))
    assert sorted(s.scene for s in lerf) == sorted(LERF_SCENES)
    assert [s.scene for s in scannet] == list(SCANNET_SCENES)
    assert [s.scene for s in synthetic] == ["demo", "open_backdrop"]
    assert all(s.preprocess == "oracle" for s in synthetic)
    from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig

    variant = SyntheticSceneConfig(**synthetic[1].synthetic)  # the generator takes the config's fields
    assert not variant.transparent_backdrop and variant.clutter == 3 and len(variant.categories) == 6
    for scene in lerf:
        assert scene.dataparser == "colmap" and scene.labels == f"lerf_ovs/label/{scene.scene}"
    for scene in scannet:
        assert scene.dataparser == "scannet-data" and scene.data == f"scannet/scene{scene.scene}"
        assert f"scene{scene.scene}_vh_clean_2.ply" in " ".join(scene.dataparser_args)
        assert scene.exclude_classes == ["wall", "floor", "ceiling"]


def test_bad_configs(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    cases = {"suite: lerf-ovs\nscene: x\ndata: y\nmin_cluster: 5\n": "unknown key 'min_cluster'",
             "suite: lerf-ovs\nscene: x\n": "missing key 'data'",
             "suite: kitti\nscene: x\ndata: y\n": "suite 'kitti' is not one of",
             "suite: scannet\nscene: x\ndata: y\niterations: many\n": "iterations must be int",
             "suite: synthetic\nscene: x\ndata: y\nsynthetic: {colour: red}\n": "synthetic.colour is no"}  # fmt: skip
    for text, message in cases.items():
        bad.write_text(text)
        with pytest.raises(SceneConfigError, match=message):
            load_scene_config(bad)


def test_table_format_and_partial_mean() -> None:
    markdown, table = selection_table({"figurines": {"selection_miou": 0.5, "selection_macc": 0.75},
                                       "ramen": {"selection_miou": 0.25, "selection_macc": 0.5}})  # fmt: skip
    lines = markdown.splitlines()
    assert lines[0].startswith("| method | mIoU figurines | mIoU teatime | mIoU ramen | mIoU waldo_kitchen | mIoU mean")
    assert (
        lines[2] == "| LangSplat (paper) | 10.16 | 11.38 | 7.92 | 9.18 | 9.66 | 8.93 | 20.34 | 11.27 | 9.09 | 12.41 |"
    )
    assert (
        lines[-1]
        == "| Ilov3Splat (ours, this run) (2/4 scenes) | 50.00 | – | 25.00 | – | 37.50 | 75.00 | – | 50.00 | – | 62.50 |"
    )
    assert table["ours"]["miou"] == [50.0, None, 25.0, None, 37.5] and table["paper"] == PAPER_TABLE1


def test_fragment_table_in_the_synthetic_tables() -> None:
    results = {"a": {"status": "done", "instance_count": 10, "instance_predicted": 16, "instance_precision_25": 0.625,
                     "instance_precision_50": 0.5625, "instance_min_iou": 0.74, "selection_count_right": 0.75},
               "b": {"status": "done", "instance_count": 6, "instance_miou": 0.9, "instance_macc": 1.0}}  # fmt: skip
    markdown, _ = suite_tables("synthetic", results, ["a", "b"])
    section = markdown.split("## Fragments and counts (x 100)")[1].split("## Scenes")[0].strip().splitlines()
    assert section[0] == ("| scene | GT instances | predicted | precision@0.25 | precision@0.5 | worst instance IoU | "
                          "queries counted right |")  # fmt: skip
    assert section[2] == "| a | 10 | 16 | 62.50 | 56.25 | 74.00 | 75.00 |"
    assert section[3] == "| b | 6 | – | – | – | – | – |"  # a result from before these metrics
    assert "Fragments" not in suite_tables("synthetic", {"b": results["b"]}, ["b"])[0]


def _write_scene(configs: Path, name: str, seed: int, variant: str = "", extra_flags: str = "") -> None:
    """A 20-iteration synthetic scene config (12 views 48x36, oracle cache) with the tiny training flags."""
    flags = ('train_args: [--pipeline.model.warmup-length, "5", --pipeline.model.refine-every, "5", '
             '--pipeline.model.semantic-start-step, "5", '
             '--pipeline.model.language-field.grids.grids.0.log2-hashmap-size, "12", '
             f'--pipeline.model.language-field.grids.grids.1.log2-hashmap-size, "12"{extra_flags}]\n')  # fmt: skip
    (configs / f"{name}.yaml").write_text(
        f"suite: synthetic\nscene: {name}\ndata: synthetic/{name}\npreprocess: oracle\niterations: 20\n"
        f"min_cluster_size: 10\nsynthetic: {{seed: {seed}, num_views: 12, width: 48, height: 36{variant}}}\n" + flags
    )


@pytest.mark.slow
def test_synthetic_suite_end_to_end_then_through_submitit(tmp_path: Path, capsys) -> None:
    """Two scenes with the local executor (--jobs 2: trained at the same time), the table and resume; then a third
    scene through submitit's local executor (each stage a job of its own, after the one before) whose training
    fails (an unknown flag): named in one line with its logs, the finished scenes kept; with the flag fixed the
    rerun trains it and keeps the rest. One test, so the suite's scenes train once for both executors."""
    from ilov3splat_ns.evaluation.benchmark import BenchmarkConfig, BenchmarkError, run_benchmark

    configs = tmp_path / "configs" / "synthetic"
    configs.mkdir(parents=True)
    # tiny_b: the open-backdrop variant (opaque light backdrop, clutter, elevations 15-70 degrees)
    _write_scene(configs, "tiny_a", 3)
    _write_scene(configs, "tiny_b", 4, ", transparent_backdrop: false, clutter: 2, elevation_range_deg: [15, 70]")
    config = BenchmarkConfig(suite="synthetic", data_root=tmp_path / "data", output_dir=tmp_path / "out",
                             configs_dir=tmp_path / "configs", jobs=2)  # fmt: skip
    table = run_benchmark(config)
    out = tmp_path / "out" / "synthetic"
    markdown = (out / "results.md").read_text()
    assert "## 3D object selection (Table 1 format; x 100)" in markdown and "| tiny_a | done |" in markdown
    assert json.loads((out / "results.json").read_text()) == json.loads(json.dumps(table))
    results = table["scenes"]
    for name in ("tiny_a", "tiny_b"):
        r = results[name]
        assert r["status"] == "done" and 0.0 <= r["selection_miou"] <= 1.0 and r["instance_count"] >= 4
        assert (tmp_path / "data" / "synthetic" / name / "ilov3splat_cache").is_dir()
        assert set(r["timings_s"]) == {"preprocess", "train", "eval"}
        # per-view numbers, not only means: the worst view is named and is the minimum
        assert r["psnr_min"] == min(v["psnr"] for v in r["per_view"].values())
        assert r["psnr_min_view"] in r["per_view"] and r["selection_worst_view"] in r["selection_per_view"]
        assert f"{r['psnr_min']:.2f} ({r['psnr_min_view']})" in markdown
        # the ns-train / ns-eval console scripts' own output: nerfstudio's FutureWarnings (it imports its modules
        # before any plugin) but none of ours, and no CUDA notice on a CPU machine
        for log in ("train.log", "eval.log"):
            text = (out / name / "logs" / log).read_text()
            future = [line for line in text.splitlines() if "FutureWarning" in line]
            assert not [line for line in future if "ilov3splat_ns" in line] and "No CUDA runtime" not in text, log
    images = sorted((tmp_path / "data" / "synthetic" / "tiny_b" / "images").glob("*.png"))
    assert np.asarray(Image.open(images[0])).shape[-1] == 3  # the variant's images are opaque RGB
    # The two scenes trained at the same time (the local executor, --jobs 2): their train stages overlap.
    spans = {name: results[name]["train_window"] for name in ("tiny_a", "tiny_b")}  # wall-clock [start, end]
    assert spans["tiny_a"][0] < spans["tiny_b"][1] and spans["tiny_b"][0] < spans["tiny_a"][1]
    # Resume: a second run redoes nothing; a missing scene is listed, not fatal.
    (configs / "absent.yaml").write_text("suite: synthetic\nscene: absent\ndata: synthetic/absent\n"
                                         "preprocess: foundation\n")  # fmt: skip
    again = run_benchmark(config)
    assert again["scenes"]["tiny_a"]["resumed"] and again["missing"] == ["absent"]
    assert "Missing (not under --data-root): absent" in (out / "results.md").read_text()

    # --executor submitit (its local executor: no SLURM here), a third scene whose training fails
    pytest.importorskip("submitit")
    from ilov3splat_ns.utils.jobs import SlurmConfig

    _write_scene(configs, "tiny_c", 5, extra_flags=', --pipeline.model.no-such-flag, "1"')
    jobs = tmp_path / "submitit"
    slurm = SlurmConfig(cluster="local", gpus_per_node=0, cpus_per_task=1, mem_gb=1, timeout_min=30, folder=jobs)
    submitted = BenchmarkConfig(suite="synthetic", data_root=tmp_path / "data", output_dir=tmp_path / "out",
                                configs_dir=tmp_path / "configs", jobs=2, executor="submitit", slurm=slurm)  # fmt: skip
    capsys.readouterr()
    with pytest.raises(BenchmarkError) as failed:
        run_benchmark(submitted)
    message = str(failed.value)
    assert "\n" not in message and message.startswith("1 scene(s) failed: tiny_c: train job (job ")
    assert f"log: {out / 'tiny_c' / 'logs' / 'train.log'}" in message  # the training's own log, and the job's
    assert f"log: {jobs}" in message and message.endswith("rerun the same command to resume")
    printed = capsys.readouterr().out
    assert f"submitit folder and per-job logs: {jobs}" in printed
    assert "tiny_c: preprocess job " in printed and "tiny_c: train job " in printed
    assert "tiny_c: eval job" not in printed  # never submitted after the failed training
    assert " job " not in printed.replace("tiny_c: preprocess job ", "").replace("tiny_c: train job ", "")
    # (the finished scenes tiny_a and tiny_b submit no job)
    _write_scene(configs, "tiny_c", 5)
    table = run_benchmark(submitted)
    assert table["scenes"]["tiny_a"]["resumed"] and table["scenes"]["tiny_b"]["resumed"]
    c = table["scenes"]["tiny_c"]
    assert c["status"] == "done" and set(c["timings_s"]) == {"preprocess", "train", "eval"}
    assert 0.0 <= c["selection_miou"] <= 1.0 and c["instance_count"] >= 4
    printed = capsys.readouterr().out
    # the failed run's preprocess job built the cache: no job for it now, a job for each stage after it
    assert "tiny_c: preprocess done before, no job" in printed and "tiny_c: preprocess job " not in printed
    for stage in ("train", "eval"):
        assert f"tiny_c: {stage} job " in printed
    # within a scene the jobs ran one after the other
    times = json.loads((out / "tiny_c" / "stage_times.json").read_text())
    assert times["preprocess"]["window"][1] <= times["train"]["window"][0] <= times["eval"]["window"][0]
    assert "| tiny_c | done |" in (out / "results.md").read_text()
