"""Object-map query time after loading, for K objects (target: <= 10 ms for 1,000 objects on the CPU).

A map of K objects with random unit 512-d embeddings is written to a temporary folder (the format of
docs/object_map.md), loaded once, then queried:

- score + select: the query text already encoded (a repeated query; ObjectMap remembers each string's embedding);
- new text, oracle encoder: a string never seen, encoded by the synthetic caches' encoder;
- new text, CLIP ViT-B-16 text tower (random weights, same compute as real ones; --no-clip skips it): the encode
  is reported separately, it is the text tower's forward pass and not the map's.

    OMP_NUM_THREADS=1 python benchmarks/object_map_query.py                 # 1,000 objects
    python benchmarks/object_map_query.py --objects 1000 10000 --repeats 200

Prints the median and 90th percentile in milliseconds.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Callable, List

import numpy as np

from ilov3splat_ns.encoders.base import TextEncoderSpec
from ilov3splat_ns.encoders.oracle import ORACLE_SCHEME
from ilov3splat_ns.object_map import MapObject, ObjectMap
from ilov3splat_ns.object_map.format import MapManifest, write_object_map
from ilov3splat_ns.query.relevancy import CANONICAL_NEGATIVES, DEFAULT_TEMPERATURE
from ilov3splat_ns.query.selection import SelectionConfig


def write_random_map(folder: Path, num_objects: int, spec: TextEncoderSpec, seed: int = 0) -> None:
    gen = np.random.default_rng(seed)
    embeddings = gen.standard_normal((num_objects, spec.dim)).astype(np.float32)
    embeddings /= np.linalg.norm(embeddings, axis=1, keepdims=True)
    objects = []
    for k in range(num_objects):
        centre = gen.uniform(-5, 5, 3)
        objects.append(MapObject(id=k, num_gaussians=100, centroid=centre, aabb_min=centre - 0.1,
                                 aabb_max=centre + 0.1, obb_center=centre, obb_axes=np.eye(3),
                                 obb_half_extents=np.full(3, 0.1), opacity_mass=50.0, visible_opacity_mass=0.01,
                                 clip_scale=0.1, embedding_agreement=0.9, semantic_cluster=k // 2,
                                 labels=[("mug", 0.6)] * 5))  # fmt: skip
    manifest = MapManifest(text_encoder=spec, num_objects=num_objects, num_gaussians=num_objects * 100,
                           relevancy={"canonical_negatives": list(CANONICAL_NEGATIVES),
                                      "temperature": DEFAULT_TEMPERATURE},
                           selection=SelectionConfig().manifest())  # fmt: skip
    write_object_map(folder, manifest, objects, embeddings, np.repeat(np.arange(num_objects), 100))


def timed(fn: Callable[[int], object], repeats: int) -> List[float]:
    fn(-1)  # warm-up
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        fn(i)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def report(name: str, times: List[float]) -> None:
    print(f"  {name:<44} median {np.median(times):7.3f} ms   p90 {np.percentile(times, 90):7.3f} ms")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, nargs="+", default=[1000])
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--no-clip", action="store_true", help="skip the CLIP text tower timing")
    args = parser.parse_args()
    oracle = TextEncoderSpec.make("oracle", 512, ORACLE_SCHEME, seed=0, categories=("mug", "sink", "red toy chair"))
    clip = TextEncoderSpec.make("clip", 512, "ViT-B-16", pretrained="", random_weights_seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        for num_objects in args.objects:
            folder = Path(tmp) / f"map{num_objects}"
            write_random_map(folder, num_objects, oracle)
            start = time.perf_counter()
            scene = ObjectMap.load(folder)
            print(f"{num_objects} objects: load {1e3 * (time.perf_counter() - start):.1f} ms")
            report("score + select (text encoded before)", timed(lambda i: scene.query("red toy chair"), args.repeats))
            report("score + select, 3 queries + 1 negative", timed(
                lambda i: scene.query(["mug", "sink", "red toy chair"], negatives=["cup"]), args.repeats))  # fmt: skip
            report("new text, oracle encoder (encode included)",
                   timed(lambda i: scene.query(f"thing number {i}"), args.repeats))  # fmt: skip
            if not args.no_clip:
                write_random_map(folder, num_objects, clip)
                scene = ObjectMap.load(folder)
                encoder = scene.text_encoder()
                report("CLIP ViT-B-16 text tower: encode one text", timed(
                    lambda i: encoder.encode_text([f"clip text {i}"]), max(10, args.repeats // 10)))  # fmt: skip
                report("new text, CLIP ViT-B-16 (encode included)", timed(
                    lambda i: scene.query(f"clip query {i}"), max(10, args.repeats // 10)))  # fmt: skip
                report("score + select (CLIP map, text encoded before)",
                       timed(lambda i: scene.query("clip query 0"), args.repeats))  # fmt: skip


if __name__ == "__main__":
    main()
