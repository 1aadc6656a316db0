"""How fast the viewer's query panel answers while training runs, and whether the answer survives densification.

    python benchmarks/viewer_live_query.py [--output /tmp/live_query] [--query-step 150] [--semantic-start-step 100]

Trains `ns-train ilov3splat-short --vis viewer` on the demo scene (seed 0, its oracle cache; made once under
--output) in this process, with nerfstudio's real viewer (a viser server on a free port, no browser). At
--query-step a training callback types the query into the panel's Query box the way viser delivers a browser's edit
(the text element's value set, its callbacks run on viser's threads), then training goes on. It prints the seconds
(and steps) from typing to the answer in the status line, checks the answer after the next densification (labels
and mask on the current Gaussians, the answer's Gaussians the descendants of the answered ones), types a second query
(the clustering reused), presses Cluster instances (a background re-cluster) and prints those times, then stops.
"""

from __future__ import annotations

import argparse
import socket
import time
from pathlib import Path

import torch


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class _Probe:
    """The training callback that plays the user (after every iteration, on the training thread)."""

    def __init__(self, trainer, query: str, second: str, query_step: int) -> None:
        self.trainer, self.query, self.second, self.query_step = trainer, query, second, query_step
        self.model = trainer.pipeline.model
        self.panel = trainer.pipeline.Ilov3Splat
        self.phase, self.report = "wait", []

    def _type(self, text: str) -> None:
        self.panel._elements["query"].gui_handle.value = text  # as viser applies a browser's edit: callbacks run
        self.t0, self.s0 = time.perf_counter(), self.trainer.step

    def _answered(self, text: str) -> bool:
        return self.panel.idle(timeout=0) and self.panel._get("status").startswith(repr(text))

    def _say(self, what: str) -> None:
        line = f"{what}: {time.perf_counter() - self.t0:.1f} s, {self.trainer.step - self.s0} training steps"
        self.report.append(line)
        print("[live query] " + line + f" | {self.panel._get('status')[:160]}", flush=True)

    def __call__(self, step: int) -> None:
        panel, model = self.panel, self.model
        if self.phase == "wait" and step >= self.query_step:
            self._type(self.query)
            self.phase = "typed"
        elif self.phase == "typed" and self._answered(self.query):
            self._say(f"first query {self.query!r} (clusters in the background, then answers)")
            self.mask = panel._results[0].selection.mask.clone()
            model.start_lineage("probe")
            self.phase = "answered"
        elif self.phase == "answered":
            lineage = model.follow_lineage("probe")
            if lineage is None:
                return
            mask = panel._results[0].selection.mask
            labels = panel._run.clustering().labels
            valid = labels.shape[0] == model.num_points == mask.shape[0] and torch.equal(mask, self.mask[lineage])
            line = (f"after the densification at step {step}: {model.num_points} Gaussians, labels {labels.shape[0]}, "
                    f"answer {int(mask.sum())} Gaussians, valid {valid}")  # fmt: skip
            self.report.append(line)
            print("[live query] " + line, flush=True)
            self._type(self.second)
            self.phase = "second"
        elif self.phase == "second" and self._answered(self.second):
            self._say(f"second query {self.second!r} (the clustering reused)")
            self.before = panel._clustered_step
            self.t0, self.s0 = time.perf_counter(), self.trainer.step
            panel._elements["cluster"].cb_hook(panel._elements["cluster"])  # what a click on the button runs
            self.phase = "recluster"
        elif self.phase == "recluster" and panel.idle(timeout=0) and panel._clustered_step != self.before:
            self._say("Cluster instances (re-cluster in the background, answer again)")
            self.phase = "done"
            self.trainer.stop_training = True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=Path("/tmp/ilov3splat_live_query"))
    parser.add_argument("--query-step", type=int, default=150)
    parser.add_argument("--semantic-start-step", type=int, default=100)
    parser.add_argument("--max-num-iterations", type=int, default=900)
    parser.add_argument("--query", default="red ball")
    parser.add_argument("--second", default="blue box")
    args = parser.parse_args()

    from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation

    from ilov3splat_ns.ilov3splat_config import ilov3splat_short_trainer_config
    from ilov3splat_ns.preprocess.oracle import OracleCacheConfig, build_oracle_cache
    from ilov3splat_ns.synthetic.scene import SyntheticSceneConfig, generate_scene

    scene = args.output / "scene"
    if not (scene / "ilov3splat_cache").is_dir():  # the scene and its oracle cache, made once
        generate_scene(SyntheticSceneConfig(seed=0), scene, overwrite=True)
        build_oracle_cache(OracleCacheConfig(data=scene))
    config = ilov3splat_short_trainer_config()
    config.pipeline.datamanager.dataparser.data = scene
    config.output_dir = args.output / "runs"
    config.max_num_iterations = args.max_num_iterations
    config.pipeline.model.semantic_start_step = args.semantic_start_step
    config.vis = "viewer"
    config.viewer.websocket_port = _free_port()
    config.viewer.quit_on_train_completion = True
    config.set_timestamp()
    config.save_config()
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    probe = _Probe(trainer, args.query, args.second, args.query_step)
    trainer.callbacks.append(TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], probe))
    start = time.perf_counter()
    trainer.train()
    print(f"[live query] CPU, torch threads {torch.get_num_threads()}, {time.perf_counter() - start:.0f} s of training "
          f"to step {trainer.step}; phase reached: {probe.phase}")  # fmt: skip
    for line in probe.report:
        print("  " + line)


if __name__ == "__main__":
    main()
