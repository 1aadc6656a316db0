"""The pure-PyTorch reference rasterizer against gsplat's CUDA rasterizer on gsplat's own garden fixture.

Scene (built from `gsplat_test_garden.npz`, gsplat's `assets/test_garden.npz`: 138,766 SfM points of Mip-NeRF 360
"garden", 3 cameras with world-to-camera `viewmats` [3, 4, 4], pixel intrinsics `Ks` [3, 3, 3], 648x420 -- used
as is, the conventions of `gsplat.rendering.rasterization`, as in gsplat's `_helper.load_test_data`):
- one Gaussian per point at `means3d`, colour `colors / 255` (plain RGB, no SH),
- isotropic scale = `--scale-factor` x the mean distance to the 3 nearest other points (sklearn), identity
  quaternions, opacity 0.8.
Each camera is rendered alone (C = 1, packed=False, float32) by gsplat and by the reference, optionally at
1/`--downscale` resolution (width, height and Ks divided). Per camera it reports max and mean |dRGB| and |dalpha|,
the fraction of pixels with |dRGB| > 1e-3, forward and forward+backward times (median of `--repeats`, after one
warm-up), and with `--device cuda` the peak GPU memory of each. Results go to stdout and, atomically, to `--out`.

    python benchmarks/reference_vs_gsplat_garden.py --out garden.json                   # CUDA, full resolution
    python benchmarks/reference_vs_gsplat_garden.py --device cpu --downscale 4 --out garden_cpu.json   # reference only
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Dict

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ilov3splat_ns.kernels.reference_rasterizer import reference_rasterization  # noqa: E402
from ilov3splat_ns.utils.io import atomic_write_text  # noqa: E402

DEFAULT_FIXTURE = REPO / ".." / "shared" / "fixtures" / "gsplat_test_garden.npz"
OPACITY = 0.8


def load_scene(path: Path, scale_factor: float, device: torch.device):
    from sklearn.neighbors import NearestNeighbors

    with np.load(path) as npz:
        data = {k: npz[k] for k in npz.files}
    missing = {"means3d", "colors", "viewmats", "Ks", "width", "height"} - set(data)
    if missing:
        raise ValueError(f"{path}: missing arrays {sorted(missing)}; expected gsplat's test_garden.npz layout")
    points = data["means3d"].astype(np.float32)
    distances, _ = NearestNeighbors(n_neighbors=4).fit(points).kneighbors(points)
    spacing = distances[:, 1:].mean(axis=1)  # column 0 is the point itself
    n = len(points)
    scene = {
        "means": torch.from_numpy(points),
        "quats": torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1),
        "scales": torch.from_numpy((scale_factor * spacing).astype(np.float32))[:, None].repeat(1, 3),
        "opacities": torch.full((n,), OPACITY),
        "colors": torch.from_numpy(data["colors"].astype(np.float32) / 255.0),
    }
    scene = {k: v.to(device) for k, v in scene.items()}
    cameras = {
        "viewmats": torch.from_numpy(data["viewmats"]).float().to(device),
        "Ks": torch.from_numpy(data["Ks"]).float().to(device),
        "width": int(data["width"]),
        "height": int(data["height"]),
    }
    return scene, cameras


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_renderer(render: Callable, scene: Dict, device: torch.device, repeats: int):
    """Median forward and forward+backward milliseconds, the outputs of the last run and peak memory."""
    fwd, total = [], []
    for i in range(repeats + 1):
        _sync(device)
        t0 = time.perf_counter()
        with torch.no_grad():
            render(scene)
        _sync(device)
        t1 = time.perf_counter()
        params = {k: v.detach().clone().requires_grad_(True) for k, v in scene.items()}
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        _sync(device)
        t2 = time.perf_counter()
        rgb, alpha, meta = render(params)
        (rgb.square().sum() + alpha.sum()).backward()
        _sync(device)
        t3 = time.perf_counter()
        if i > 0:
            fwd.append(1000 * (t1 - t0))
            total.append(1000 * (t3 - t2))
    peak_mb = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None
    grads = {k: v.grad.detach() for k, v in params.items()}
    return (
        {
            "forward_ms": statistics.median(fwd),
            "forward_backward_ms": statistics.median(total),
            "peak_memory_mb": peak_mb,
            "visible_gaussians": int((meta["radii"] > 0).sum()),
        },
        rgb.detach(),
        alpha.detach(),
        grads,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--fixture", type=Path, default=None, help=f"default: {DEFAULT_FIXTURE}")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--downscale", type=int, default=1, help="render at 1/N resolution")
    parser.add_argument("--scale-factor", type=float, default=1.0, help="scale = this x mean 3-NN distance")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = parser.parse_args()

    fixture = args.fixture if args.fixture is not None else DEFAULT_FIXTURE
    if not fixture.is_file():
        print(
            f"reference_vs_gsplat_garden.py: skipped, fixture not found at {fixture} (pass --fixture PATH)",
            file=sys.stderr,
        )
        sys.exit(0 if args.fixture is None else 2)
    if args.downscale < 1 or args.repeats < 1 or args.scale_factor <= 0:
        print(
            "reference_vs_gsplat_garden.py: --downscale and --repeats must be >= 1, --scale-factor > 0", file=sys.stderr
        )
        sys.exit(2)
    try:
        device = torch.device(args.device)
    except RuntimeError:
        print(f"reference_vs_gsplat_garden.py: --device {args.device!r} is not a torch device", file=sys.stderr)
        sys.exit(2)
    if device.type == "cuda" and not torch.cuda.is_available():
        print(
            "reference_vs_gsplat_garden.py: --device cuda but CUDA is not available; use --device cpu", file=sys.stderr
        )
        sys.exit(2)

    scene, cameras = load_scene(fixture, args.scale_factor, device)
    width, height = cameras["width"] // args.downscale, cameras["height"] // args.downscale
    Ks = cameras["Ks"].clone()
    Ks[:, :2, :] /= args.downscale

    renderers = {"reference": reference_rasterization}
    if device.type == "cuda":
        from gsplat.rendering import rasterization

        renderers = {"gsplat": rasterization, "reference": reference_rasterization}
    else:
        print("gsplat part skipped: its kernels need CUDA (reference timings only)", file=sys.stderr)

    results: Dict = {
        "fixture": str(fixture),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "gaussians": int(scene["means"].shape[0]),
        "image": [width, height],
        "downscale": args.downscale,
        "scale_factor": args.scale_factor,
        "opacity": OPACITY,
        "cameras": [],
    }
    for c in range(cameras["viewmats"].shape[0]):
        viewmat, K = cameras["viewmats"][c : c + 1], Ks[c : c + 1]
        entry: Dict = {"camera": c}
        outputs = {}
        for name, fn in renderers.items():

            def render(params, fn=fn):
                return fn(
                    params["means"],
                    params["quats"],
                    params["scales"],
                    params["opacities"],
                    params["colors"],
                    viewmat,
                    K,
                    width,
                    height,
                    packed=False,
                )

            timing, rgb, alpha, grads = time_renderer(render, scene, device, args.repeats)
            entry[name] = timing
            outputs[name] = (rgb, alpha, grads)
        entry["mean_alpha"] = float(outputs["reference"][1].mean())
        if "gsplat" in outputs:
            (rgb_g, alpha_g, grads_g), (rgb_r, alpha_r, grads_r) = outputs["gsplat"], outputs["reference"]
            d_rgb, d_alpha = (rgb_g - rgb_r).abs(), (alpha_g - alpha_r).abs()
            entry["max_abs_drgb"] = float(d_rgb.max())
            entry["mean_abs_drgb"] = float(d_rgb.mean())
            entry["max_abs_dalpha"] = float(d_alpha.max())
            entry["mean_abs_dalpha"] = float(d_alpha.mean())
            entry["frac_pixels_drgb_gt_1e-3"] = float((d_rgb.amax(-1) > 1e-3).float().mean())
            entry["grad_rel_error"] = {
                k: float((grads_g[k] - grads_r[k]).norm() / grads_g[k].norm().clamp_min(1e-20)) for k in grads_g
            }
        results["cameras"].append(entry)
        print(json.dumps(entry), flush=True)

    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, json.dumps(results, indent=2))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
