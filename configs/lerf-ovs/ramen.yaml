# LERF-OVS "ramen" (paper Table 1). Data as LangSplat released it: lerf_ovs/ramen/images + sparse/0 (COLMAP),
# labels in lerf_ovs/label/ramen/frame_XXXXX.json.
suite: lerf-ovs
scene: ramen
data: lerf_ovs/ramen
dataparser: colmap
dataparser_args: [--colmap-path, sparse/0, --images-path, images, --downscale-factor, "1"]
labels: lerf_ovs/label/ramen
preprocess: foundation
iterations: 30000
# Authors' settings (50); the paper used 20-100 by scene complexity without listing per-scene values.
min_cluster_size: 50
selection_threshold: 0.85
