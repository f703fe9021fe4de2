# The paper's parameters (WACV 2025, main text + reference code; see docs/profiles.md).
device: auto
map:
  field_radius_m: 1.0
  truncation_m: 0.1
  geometry_factor: 20.0
  hidden_dim: 32
  parent_rule: closest
  encoding:
    kind: permutohedral
    levels: 16
    features_per_level: 2
    log2_table_size: 12
    coarsest_scale: 1.0
    finest_scale: 0.0001
    init_scale: 0.00001
training:
  iterations_per_frame: 5
  fields_per_step: 32
  rays_per_field: 512
  uniform_samples: 8
  depth_samples: 16
  color_weight: 1.0
  depth_weight: 1.0
  huber_delta_m: 0.05
  freespace_weight: 40.0
  tsdf_weight: 50.0
  learning_rate: 0.001
  weight_decay: 0.00001
  adam_eps: 1.0e-15
queries:
  knn: 2
  distance_factor: 10.0
engine:
  mode: continuous
