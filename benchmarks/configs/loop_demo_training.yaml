# The demo's training budget (ngm_service/demo.py FULL.training, cpu profile otherwise), for
#   ngm-bench loop --config benchmarks/configs/loop_demo_training.yaml ...
training:
  fields_per_step: 32
  rays_per_field: 64
  learning_rate: 0.01
