"""Instance decoding + text query time vs number of Gaussians (docs/method.md §6).

Synthetic but scene-shaped input: the positions of gsplat's "garden" fixture (138,766 SfM points) tiled with jitter
up to N; the scene is cut into spatial regions (nearest of R random seed points), every region is an object whose
Gaussians share an 8-d instance feature blob (some regions share a blob, so stage 2 has objects to split) and a
CLIP-like 512-d embedding. Opacities: 20 % below 0.05 (left out of the subsample).

    python benchmarks/clustering_speed.py                          # 100k and 1M, CPU
    python benchmarks/clustering_speed.py --device cuda --sizes 1000000
    python benchmarks/clustering_speed.py --sweep                  # the query with the 20-scale sweep

Prints seconds per stage. On CUDA: cuML HDBSCAN / DBSCAN when importable, else CPU clustering with the
nearest-neighbour assignment on the GPU.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ilov3splat_ns.query.clustering import ClusteringConfig, cluster_instances
from ilov3splat_ns.query.relevancy import (
    CANONICAL_NEGATIVES,
    best_scale_relevancy,
    representative_indices,
    select_instances,
)

DEFAULT_FIXTURE = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "gsplat_test_garden.npz"


def garden_positions(num_points: int, fixture: Path, rng: np.random.Generator) -> np.ndarray:
    """[N, 3] garden points tiled to N, each copy jittered by a fraction of the median point spacing."""
    if not fixture.is_file():
        raise SystemExit(f"benchmarks/clustering_speed.py: fixture {fixture} not found; pass --fixture PATH.")
    base = np.load(fixture)["means3d"].astype(np.float64)
    from scipy.spatial import cKDTree

    spacing = float(np.median(cKDTree(base).query(base, k=2)[0][:, 1]))
    reps = -(-num_points // base.shape[0])
    tiled = np.tile(base, (reps, 1))[:num_points]
    extra = num_points - base.shape[0]
    if extra > 0:
        tiled[base.shape[0] :] += rng.normal(scale=0.5 * spacing, size=(extra, 3))
    return tiled


def make_scene(num_points: int, args, rng: np.random.Generator):
    positions = garden_positions(num_points, args.fixture, rng)
    from scipy.spatial import cKDTree

    seeds = positions[rng.choice(num_points, size=args.regions, replace=False)]
    region = cKDTree(seeds).query(positions, k=1, workers=2)[1]
    blob_of_region = rng.integers(0, args.blobs, size=args.regions)
    blob_centres = rng.normal(scale=3.0, size=(args.blobs, 8))
    features = blob_centres[blob_of_region[region]] + rng.normal(scale=0.1, size=(num_points, 8))
    transparent = rng.random(num_points) < 0.2
    opacities = np.where(transparent, rng.uniform(0.0, 0.05, num_points), rng.uniform(0.05, 1.0, num_points))
    return positions.astype(np.float32), features.astype(np.float32), opacities.astype(np.float32), region


def run(num_points: int, args) -> None:
    rng = np.random.default_rng(0)
    device = torch.device(args.device)
    t0 = time.perf_counter()
    positions, features, opacities, region = make_scene(num_points, args, rng)
    feats_t = torch.from_numpy(features).to(device)
    pos_t = torch.from_numpy(positions).to(device)
    opa_t = torch.from_numpy(opacities).to(device)
    gen_s = time.perf_counter() - t0

    config = ClusteringConfig(
        backend=args.backend, max_points=args.max_points, stage1_points=args.stage1_points, num_jobs=args.jobs
    )
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    result = cluster_instances(feats_t, pos_t, opa_t, config)
    if device.type == "cuda":
        torch.cuda.synchronize()
    cluster_s = time.perf_counter() - t0

    # Query as `answer_queries(decode="representatives")` runs it: CLIP-like per-object embeddings decoded only
    # at <= 256 representatives per instance, the 20-scale sweep and the selection there, the kept instances
    # expanded to all their Gaussians by label. The query is object 0's embedding plus noise.
    gen = torch.Generator().manual_seed(0)
    dim = args.embed_dim
    object_emb = F.normalize(torch.randn(args.regions, dim, generator=gen), dim=-1).to(device)
    other_emb = torch.roll(object_emb, 1, dims=0)
    region_t = torch.from_numpy(region).to(device)
    query = F.normalize(object_emb[0].cpu() + 0.5 * F.normalize(torch.randn(dim, generator=gen), dim=0), dim=-1)
    query = query.to(device)
    negatives = F.normalize(torch.randn(len(CANONICAL_NEGATIVES), dim, generator=gen), dim=-1).to(device)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    labels = result.labels
    idx = representative_indices(labels)
    noise = 0.02 * torch.randn(idx.shape[0], dim, device=device)

    def embed_fn(scale: float) -> torch.Tensor:
        # Stand-in for the scale-conditioned decoder: blends towards another object's embedding with scale.
        rep_region = region_t[idx]
        return F.normalize(object_emb[rep_region] + noise + (scale - 0.05) * other_emb[rep_region], dim=-1)

    scales = None if args.sweep else [0.05]
    sweep = best_scale_relevancy(embed_fn, scales, query, negatives, labels[idx])
    selection = select_instances(sweep.relevancy, labels[idx])
    kept = torch.tensor([inst.id for inst in selection.instances], device=device, dtype=labels.dtype)
    mask = torch.isin(labels, kept)
    if device.type == "cuda":
        torch.cuda.synchronize()
    query_s = time.perf_counter() - t0

    hit = region[mask.cpu().numpy()]
    precision = float((hit == 0).mean()) if hit.size else 0.0
    line = (
        f"N={num_points:>8d} device={device.type} backend={result.backend} clustered={result.num_clustered} "
        f"| cluster {cluster_s:6.2f} s | query ({'20 scales' if args.sweep else '1 scale'}, {idx.numel()} "
        f"representatives) {query_s * 1e3:7.1f} ms | (scene generation {gen_s:5.1f} s) "
        f"| {result.num_semantic} stage-1 clusters, {result.num_instances} instances, "
        f"noise {float((result.labels < 0).float().mean()):.3f}, "
        f"query kept {len(selection.instances)} instance(s), precision vs object 0 {precision:.3f}"
    )
    line += " | steps " + ", ".join(f"{k} {v:.2f}" for k, v in result.timings.items())
    print(line, flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--backend", default="auto", choices=["auto", "cuml", "hdbscan", "sklearn"])
    parser.add_argument("--max-points", type=int, default=100_000)
    parser.add_argument("--stage1-points", type=int, default=20_000)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--regions", type=int, default=60, help="objects in the synthetic scene")
    parser.add_argument("--blobs", type=int, default=40, help="distinct instance-feature blobs (≤ regions)")
    parser.add_argument("--embed-dim", type=int, default=512)
    parser.add_argument("--sweep", action="store_true", help="query with the 20-scale sweep (else one scale)")
    parser.add_argument("--fixture", type=Path, default=DEFAULT_FIXTURE)
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        message = "benchmarks/clustering_speed.py: --device cuda but CUDA is unavailable; use --device cpu."
        print(message, file=sys.stderr)
        raise SystemExit(2)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}", flush=True)
    for size in args.sizes:
        run(size, args)


if __name__ == "__main__":
    main()
