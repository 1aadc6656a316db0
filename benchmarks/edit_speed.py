"""How long `ilov3splat-edit` takes on a run, step by step: open, select, write the PLY, the checkpoint and clustering.

    python benchmarks/edit_speed.py --load-config RUN/config.yml --remove "red ball" [--output-root /tmp/edits]

Opens the run and loads (or builds, untimed) its clustering, then times `plan_edit` (the queries and the selection)
and `write_edited_scene` (PLY, subset checkpoint, restricted clustering, config, record) into a new folder under
`--output-root` per repeat, the hidden-selection frame of the viewer (`render_rgb` with a mask) against the plain
frame, and prints the medians (docs/performance.md, Editing).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--load-config", type=Path, required=True)
    parser.add_argument("--remove", nargs="+", default=["red ball"])
    parser.add_argument("--output-root", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    from ilov3splat_ns.editing.scene_edit import plan_edit, write_edited_scene
    from ilov3splat_ns.trained_run import TrainedRun

    start = time.perf_counter()
    run = TrainedRun.load(args.load_config)
    opened = time.perf_counter() - start
    run.clustering()
    sync = torch.cuda.synchronize if run.device.type == "cuda" else (lambda: None)
    root = args.output_root or Path(tempfile.mkdtemp(prefix="edit_speed_"))
    plans, writes, plain, hidden = [], [], [], []
    _, camera = run.eval_views()[0]
    for repeat in range(args.repeats):
        start = time.perf_counter()
        plan = plan_edit(run, remove=args.remove)
        plans.append(time.perf_counter() - start)
        start = time.perf_counter()
        write_edited_scene(run, plan, root / f"edit_{repeat}")
        writes.append(time.perf_counter() - start)
        for keep, times in ((None, plain), (plan.keep, hidden)):
            sync()
            start = time.perf_counter()
            run.render_rgb(camera, keep)
            sync()
            times.append(time.perf_counter() - start)
    width, height = int(camera.width[0]), int(camera.height[0])
    print(f"device {run.device}, {run.num_gaussians} Gaussians, {plan.keep.sum().item()} kept; open {opened:.2f} s")
    print(f"select (plan_edit) {statistics.median(plans):.3f} s, write (PLY, checkpoint, clustering) "
          f"{statistics.median(writes):.3f} s; frame {width}x{height}: plain {statistics.median(plain) * 1e3:.1f} ms, "
          f"selection hidden {statistics.median(hidden) * 1e3:.1f} ms; outputs under {root}")  # fmt: skip


if __name__ == "__main__":
    main()
