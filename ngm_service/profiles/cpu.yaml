# Reduced budget for a 2-core CPU, tuned by measurement on office0 (docs/profiles.md).
device: cpu
map:
  field_radius_m: 1.0
  truncation_m: 0.1
  encoding:
    kind: permutohedral
    # the paper's 16 levels minus the 4 finest (lattice spacing below 2.3 mm, finer than the
    # 5 cm F1 threshold and the 2 cm mesh can use): same office0 F1, 25 % less encoding work
    levels: 12
    finest_scale: 0.0011659144011798323  # = the paper's level 12 of 16 (geomspace 1 .. 1e-4)
    features_per_level: 2
    log2_table_size: 12
  # geometry and colour from the first keyframe that sees a field; the network learns the
  # residual (docs/method.md "Explicit prior"): live maps complete at the end of the stream
  prior:
    enabled: true
  # plan new fields from a quarter of the rows and columns: same fields, 1/16 of the points
  instantiation_stride: 4
training:
  iterations_per_frame: 5
  fields_per_step: 8
  rays_per_field: 512
  uniform_samples: 8
  depth_samples: 16
  learning_rate: 0.005
queries:
  mesh_band_factor: 1.0
  mesh_skip_weight: 0.01
engine:
  mode: continuous
