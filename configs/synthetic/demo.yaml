# The synthetic table-top demo (ilov3splat-demo's scene and method): generated into synthetic/demo under
# --data-root when missing, with an oracle semantic cache (SYNTHETIC: measures the 3D pipeline, not SAM/CLIP/DINO).
suite: synthetic
scene: demo
data: synthetic/demo
dataparser: nerfstudio-data
preprocess: oracle
method: ilov3splat-short  # the demo's short CPU recipe (its 600 iterations, semantic losses from 200)
iterations: 600
min_cluster_size: 50
selection_threshold: 0.85
synthetic: {seed: 0}
