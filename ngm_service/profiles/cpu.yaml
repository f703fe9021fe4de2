# Reduced budget for a 2-core CPU, tuned by measurement on office0 (docs/profiles.md).
device: cpu
map:
  field_radius_m: 1.0
  truncation_m: 0.1
  encoding:
    kind: permutohedral
    levels: 16
    features_per_level: 2
    log2_table_size: 12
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
