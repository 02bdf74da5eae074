recipe: supervised
preset: bench
seed: 5
device: auto
deterministic: true
checkpoint_every: 256
eval_every: 0
on_nonfinite: raise
keep_checkpoint: true
precision: fp32
model:
  encoder: resnet18
  pretrained: false
  pretrained_path: null
  min_depth: 0.1
  max_depth: 10.0
  init_depth: null
  layer_scale_init: null
  decoder: monodepth2
  encoder_args: {}
  factory: null
  factory_args: {}
  compile: false
data:
  train: synthetic/hm3d
  test:
  - synthetic/hm3d
  - synthetic/va
  - synthetic/nyu
  - synthetic/replica
  size:
  - 48
  - 48
  train_limit: 2048
  test_limit: 240
  test_split: test
  num_workers: 0
  options:
    synthetic/hm3d:
      views_per_environment: 8
    synthetic/hypersim:
      views_per_environment: 8
    synthetic/replica:
      views_per_environment: 60
    synthetic/va:
      views_per_environment: 8
    synthetic/nyu:
      views_per_environment: 4
meta:
  epochs: 1
  inner_steps: 4
  inner_lr: 0.003
  meta_lr: 0.5
  batch_size: 8
  mode: same
  augment: false
  discard_bn_stats: false
pretrain:
  epochs: 1
  lr: 0.001
  weight_decay: 0.1
  batch_size: 8
  optimizer: adamw
  schedule: constant
  min_lr: 0.0
  accumulation_steps: 1
train:
  epochs: 9
  lr: 0.001
  weight_decay: 0.01
  batch_size: 8
  optimizer: adamw
  schedule: cosine
  min_lr: 0.0
  accumulation_steps: 1
grad_accum:
  setting: 1
  steps: 4
  lr: 0.0012
  epochs: 1
loss:
  smoothness_weight: 0.0
distributed:
  mode: synced
