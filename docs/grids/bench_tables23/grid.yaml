name: 'Tables 2-3 (bench protocol): meta-initialization vs DSL, random init'
description: meta_init (1 meta epoch of L = 4 inner SGD steps at the piloted alpha,
  then 5 supervised epochs) against DSL (5 epochs) and DSL for as many gradient steps
  and images (1 x 4 + 5 = 9 epochs); 2,048 HM3D-stand-in images at 48 x 48.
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
- resnet34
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
cells:
- method: dsl
  encoder: resnet18
  seed: 5
- method: dsl_matched
  encoder: resnet18
  seed: 5
- method: meta_init
  encoder: resnet18
  seed: 5
- method: dsl
  encoder: resnet18
  seed: 6
- method: dsl_matched
  encoder: resnet18
  seed: 6
- method: meta_init
  encoder: resnet18
  seed: 6
- method: dsl
  encoder: resnet18
  seed: 7
- method: dsl_matched
  encoder: resnet18
  seed: 7
- method: meta_init
  encoder: resnet18
  seed: 7
- method: dsl
  encoder: resnet18
  seed: 8
- method: dsl_matched
  encoder: resnet18
  seed: 8
- method: meta_init
  encoder: resnet18
  seed: 8
- method: dsl
  encoder: resnet18
  seed: 9
- method: dsl_matched
  encoder: resnet18
  seed: 9
- method: meta_init
  encoder: resnet18
  seed: 9
