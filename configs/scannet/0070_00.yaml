# ScanNet scene0070_00 (paper Table 2, OpenGaussian's scene list). Data: scannet/scene0070_00 after the .sens export
# (color/, depth/, pose/, intrinsic/) plus scene0070_00_vh_clean_2.ply, _vh_clean_2.0.010000.segs.json and
# .aggregation.json.
suite: scannet
scene: "0070_00"
data: scannet/scene0070_00
dataparser: scannet-data
dataparser_args: [--ply-file-path, "{data}/scene0070_00_vh_clean_2.ply"]
preprocess: foundation
iterations: 30000
min_cluster_size: 50
exclude_classes: [wall, floor, ceiling]
