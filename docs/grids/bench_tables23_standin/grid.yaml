name: 'Tables 2-3 (bench protocol): meta-initialization vs DSL, stand-in pretrained
  encoders'
description: As the random-init grid, every encoder initialised from the ImageNet
  stand-in.
recipes:
- name: supervised
  id: dsl
  label: DSL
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
overrides:
  preset: bench
  model.pretrained_path: standin
