"""Instance decoding + text query time vs number of Gaussians (docs/method.md §6).

Synthetic but scene-shaped input: the positions of gsplat's "garden" fixture (138,766 SfM points) tiled with jitter
up to N; the scene is cut into spatial regions (nearest of R random seed points), every region is an object whose
Gaussians share an 8-d instance feature blob (some regions share a blob, so stage 2 has objects to split) and a
16-d language code, decoded to 512-d by the model's LanguageDecoder (random weights). Opacities: 20 % below 0.05
(left out of the subsample). The query is the project's own (`answer_on_representatives`, 20-scale sweep with
--sweep), timed as the median of --query-repeats after one warm-up query; the hash-grid language field is timed
apart at the number of representatives (the codes themselves are a stand-in table).

    python benchmarks/clustering_speed.py                          # 100k and 1M, CPU
    python benchmarks/clustering_speed.py --device cuda --sizes 1000000
    python benchmarks/clustering_speed.py --sweep                  # the query with the 20-scale sweep

Prints seconds per stage. On CUDA: cuML HDBSCAN / DBSCAN when importable, else CPU clustering with the
feature-space nearest-neighbour assignment on the GPU. --traceback-after S prints every thread's stack after S
seconds (for a run stopped by a time limit: where it was).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ilov3splat_ns.clustering.two_stage import ClusteringConfig, cluster_instances, resolve_backend
from ilov3splat_ns.fields.decoders import LanguageDecoder
from ilov3splat_ns.query.relevancy import CANONICAL_NEGATIVES, representative_indices
from ilov3splat_ns.query.scene_query import answer_on_representatives
from ilov3splat_ns.query.selection import SelectionConfig

DEFAULT_FIXTURE = Path(__file__).resolve().parents[1] / ".." / "shared" / "fixtures" / "gsplat_test_garden.npz"


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def import_backend(backend: str) -> None:
    import sklearn.cluster  # noqa: F401  (DBSCAN, and HDBSCAN's dependency)

    if backend == "hdbscan":
        import hdbscan  # noqa: F401
    elif backend == "cuml":
        import cuml.cluster  # noqa: F401


class ObjectLanguage:
    """`LanguageSource` of the synthetic scene: every object (region) has its own 16-d language code, each Gaussian
    that code plus noise, decoded by a randomly initialised `LanguageDecoder` of the model's default shape."""

    def __init__(self, region: np.ndarray, num_regions: int, device: torch.device, code_dim: int = 16) -> None:
        gen = torch.Generator().manual_seed(1)
        self.object_codes = (3.0 * torch.randn(num_regions, code_dim, generator=gen)).to(device)
        self.region = torch.from_numpy(region).to(device)
        self.code_noise = 0.05
        torch.manual_seed(2)
        self.decoder = LanguageDecoder(code_dim=code_dim).to(device).eval()
        # He-initialised and bias-free, distinct codes decode to distinct directions (cosine ~0.6 between
        # objects; default init maps every code to nearly the same one, and every object would match).
        for module in self.decoder.modules():
            if isinstance(module, torch.nn.Linear):
                torch.nn.init.kaiming_normal_(module.weight)
                torch.nn.init.zeros_(module.bias)

    def language_codes(self, indices=None):
        region = self.region if indices is None else self.region[indices]
        noise = torch.randn(region.shape[0], self.object_codes.shape[1], device=region.device)
        return self.object_codes[region] + self.code_noise * noise

    @torch.no_grad()
    def decode_language(self, codes, scale):
        return self.decoder(codes, float(scale)).embedding

    @torch.no_grad()
    def object_embedding(self, index: int, scale: float = 0.2):
        return self.decode_language(self.object_codes[index : index + 1], scale)[0]


@torch.no_grad()
def language_field_ms(num_points: int, device: torch.device, repeats: int = 5) -> float:
    """Median ms of the model's default language field (two hash grids + MLP) at ``num_points`` positions."""
    from ilov3splat_ns.fields.language_field import LanguageFieldConfig

    field = LanguageFieldConfig().setup().to(device)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], device=device)
    means = torch.rand(num_points, 3, device=device) * 2 - 1
    times = []
    for _ in range(repeats + 1):
        sync(device)
        t0 = time.perf_counter()
        field(means, aabb)
        sync(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:])) * 1e3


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
    # The clustering libraries' imports (hdbscan pulls in scikit-learn: ~2.5 s on the dev CPU) are a once-per-
    # process cost, timed apart from the clustering.
    t0 = time.perf_counter()
    import_backend(resolve_backend(config.backend, device.type == "cuda"))
    import_s = time.perf_counter() - t0
    sync(device)
    t0 = time.perf_counter()
    result = cluster_instances(feats_t, pos_t, opa_t, config)
    sync(device)
    cluster_s = time.perf_counter() - t0

    # The query is `answer_on_representatives`, the code `answer_queries` runs (decode="representatives"), on
    # per-object language codes decoded by the model's own (randomly initialised) LanguageDecoder; the text
    # embedding is object 0's decoded embedding plus noise. Text encoding is not timed (one CLIP text pass).
    source = ObjectLanguage(region, args.regions, device)
    query = F.normalize(source.object_embedding(0) + 0.3 * F.normalize(torch.randn(source.decoder.clip_dim, device=device),
                                                                        dim=0), dim=-1)[None]  # fmt: skip
    # Canonical negatives like CLIP's "object" / "stuff": a little like everything (decoded random codes).
    gen = torch.Generator().manual_seed(0)
    negative_codes = 3.0 * torch.randn(len(CANONICAL_NEGATIVES), source.object_codes.shape[1], generator=gen)
    negatives = source.decode_language(negative_codes.to(device), 0.2)
    scales = None if args.sweep else [0.05]
    labels = result.labels

    def one_query():
        return answer_on_representatives(source, ["object 0"], result, labels, None, query, negatives, None,
                                         SelectionConfig(), scales)[0]  # fmt: skip

    times = []
    for _ in range(args.query_repeats + 1):  # the first call warms up (CUDA kernels, cuBLAS) and is not counted
        sync(device)
        t0 = time.perf_counter()
        answer = one_query()
        sync(device)
        times.append(time.perf_counter() - t0)
    query_s = float(np.median(times[1:])) if len(times) > 1 else times[0]
    first_query_s = times[0]
    mask = answer.selection.mask
    num_reps = representative_indices(labels).numel()
    # What the run's hash-grid language field costs at that many points (codes above are a stand-in table).
    field_ms = language_field_ms(num_reps, device)
    hit = region[mask.cpu().numpy()]
    precision = float((hit == 0).mean()) if hit.size else 0.0
    line = (
        f"N={num_points:>8d} device={device.type} backend={result.backend} clustered={result.num_clustered} "
        f"| cluster {cluster_s:6.2f} s | query ({'20 scales' if args.sweep else '1 scale'}, {num_reps} "
        f"representatives) {query_s * 1e3:7.1f} ms (median of {args.query_repeats}; first {first_query_s * 1e3:.0f} ms)"
        f" + language field there {field_ms:.1f} ms | (scene generation {gen_s:5.1f} s, imports {import_s:.1f} s) "
        f"| {result.num_semantic} stage-1 clusters, {result.num_instances} instances, "
        f"noise {float((result.labels < 0).float().mean()):.3f}, "
        f"query kept {len(answer.selection.instances)} instance(s), precision vs object 0 {precision:.3f}"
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
    parser.add_argument("--sweep", action="store_true", help="query with the 20-scale sweep (else one scale)")
    parser.add_argument("--traceback-after", type=float, default=0.0, help="dump stacks after this many s (0: off)")
    parser.add_argument("--query-repeats", type=int, default=5, help="timed queries after one warm-up query")
    parser.add_argument("--fixture", type=Path, default=DEFAULT_FIXTURE)
    args = parser.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        message = "benchmarks/clustering_speed.py: --device cuda but CUDA is unavailable; use --device cpu."
        print(message, file=sys.stderr)
        raise SystemExit(2)
    if args.traceback_after > 0:
        import faulthandler

        faulthandler.dump_traceback_later(args.traceback_after, exit=False)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}", flush=True)
    for size in args.sizes:
        run(size, args)


if __name__ == "__main__":
    main()
