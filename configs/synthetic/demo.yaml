# The synthetic table-top demo (ilov3splat-demo's scene and training flags): generated into synthetic/demo under
# --data-root when missing, with an oracle semantic cache (SYNTHETIC: measures the 3D pipeline, not SAM/CLIP/DINO).
suite: synthetic
scene: demo
data: synthetic/demo
dataparser: nerfstudio-data
preprocess: oracle
iterations: 600
min_cluster_size: 50
selection_threshold: 0.85
train_args: [--pipeline.model.semantic-start-step, "200", --pipeline.model.instance-ramp-steps, "100",
             --pipeline.model.language-field.grids.grids.0.log2-hashmap-size, "15",
             --pipeline.model.language-field.grids.grids.1.log2-hashmap-size, "15",
             --pipeline.model.semantic-pixels, "2048", --pipeline.model.num-downscales, "0",
             --pipeline.model.warmup-length, "100", --pipeline.model.refine-every, "50",
             --pipeline.model.seed-normal-scale, "0.1", --pipeline.model.opacity-reg-weight, "0.05"]
synthetic: {seed: 0}
