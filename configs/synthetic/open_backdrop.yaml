# Issue 16's held-out variant of the synthetic table top (ilov3splat_ns.synthetic.scene.open_backdrop_scene): six
# objects (red ball and blue box twice), three uncategorised clutter objects, an opaque light backdrop that no
# geometry covers (RGB images: the model's background is learned), cameras from 15 to 70 degrees of elevation.
# CPU-sized: 24 views 128x128 and 8k seed points instead of the issue's 160x160 and 17k (docs/performance.md).
# Generated into synthetic/open_backdrop under --data-root when missing, with an oracle semantic cache.
suite: synthetic
scene: open_backdrop
data: synthetic/open_backdrop
dataparser: nerfstudio-data
preprocess: oracle
method: ilov3splat-short  # the demo's short CPU recipe (its 600 iterations, semantic losses from 200)
iterations: 600
min_cluster_size: 50
selection_threshold: 0.85
synthetic: {seed: 0, num_views: 24, width: 128, height: 128, transparent_backdrop: false, clutter: 3,
            categories: [red ball, blue box, green cylinder, red ball, yellow cone, blue box],
            placement_radius: 0.5, elevation_range_deg: [15.0, 70.0], num_sparse_points: 8000}
