name: 'Supplement (bench protocol): pretraining and gradient accumulation baselines'
recipes:
- name: supervised
  id: dsl
  label: DSL
- name: pretrain
  variants:
    lr1e-3_wd0.1:
      label: pretrain (1e-3, 0.1)
      pretrain.lr: 0.001
      pretrain.weight_decay: 0.1
    lr3e-4_wd0.1:
      label: pretrain (3e-4, 0.1)
      pretrain.lr: 0.0003
      pretrain.weight_decay: 0.1
    lr3e-4_wd0.01:
      label: pretrain (3e-4, 0.01)
      pretrain.lr: 0.0003
      pretrain.weight_decay: 0.01
- name: grad_accum
  variants:
    s1_4:
      label: grad-accum S1, 4 steps
      grad_accum.setting: 1
      grad_accum.steps: 4
    s2_4:
      label: grad-accum S2, 4 steps
      grad_accum.setting: 2
      grad_accum.steps: 4
    s1_8:
      label: grad-accum S1, 8 steps
      grad_accum.setting: 1
      grad_accum.steps: 8
    s2_8:
      label: grad-accum S2, 8 steps
      grad_accum.setting: 2
      grad_accum.steps: 8
- id: dsl_matched
  label: DSL, compute-matched
  match: meta_init
- name: meta_init
  label: +Meta (Algorithm 1)
encoders:
- resnet18
train:
- synthetic/hm3d
test:
- synthetic/hm3d
- synthetic/va
- synthetic/nyu
- synthetic/replica
seeds:
- 0
- 1
- 2
- 3
- 4
error_variance: true
compare:
- treated: meta_init
overrides:
  preset: bench
