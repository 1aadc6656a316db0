"""How fast the viewer answers a new query after clustering: text box -> per-Gaussian channels -> one frame.

    python benchmarks/viewer_query_speed.py --load-config RUN/config.yml [--width 800 --height 600]

Loads the run (clustering loaded or built once, not timed), then per query text times `QueryPanel.update_query`
(encode, scale sweep, decode, select, channels) and one `get_outputs_for_camera` at the given size (RGB render plus
the panel's one extra rasterisation), and prints the median of `--repeats`. The issue's target: <= 100 ms at 800x600
for a 300k-Gaussian scene on CUDA (docs/performance.md).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--load-config", type=Path, required=True)
    parser.add_argument("--width", type=int, default=800)
    parser.add_argument("--height", type=int, default=600)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--queries", nargs="+", default=["red ball", "blue box", "chair"])
    args = parser.parse_args()

    from ilov3splat_ns.trained_run import TrainedRun

    run = TrainedRun.load(args.load_config)
    model, panel = run.pipeline.model, run.pipeline.Ilov3Splat
    panel.attach(run)
    panel.cluster()
    _, camera = run.eval_views()[0]
    camera.rescale_output_resolution(args.height / float(camera.height[0]))
    camera.width[:] = args.width  # the viewer's aspect, centred principal point
    camera.cx[:] = args.width / 2
    sync = torch.cuda.synchronize if run.device.type == "cuda" else (lambda: None)
    query_ms, frame_ms = [], []
    for repeat in range(args.repeats + 1):
        panel._elements["query"].value = args.queries[repeat % len(args.queries)]
        sync()
        start = time.perf_counter()
        panel.update_query()
        sync()
        middle = time.perf_counter()
        outputs = model.get_outputs_for_camera(camera)
        sync()
        end = time.perf_counter()
        if repeat:  # the first repeat warms up kernels and the text encoder
            query_ms.append((middle - start) * 1e3)
            frame_ms.append((end - middle) * 1e3)
    device = torch.cuda.get_device_name() if run.device.type == "cuda" else "CPU"
    print(f"{device}: {run.num_gaussians} Gaussians, {args.width}x{args.height}, outputs {sorted(outputs)}")
    print(f"new query (update_query): {statistics.median(query_ms):.1f} ms median of {args.repeats}")
    print(f"one frame (RGB + panel outputs): {statistics.median(frame_ms):.1f} ms median")
    print(f"query to updated view: {statistics.median(query_ms) + statistics.median(frame_ms):.1f} ms")


if __name__ == "__main__":
    main()
