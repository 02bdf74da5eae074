name: 'Fig. 4 (bench protocol): first-order MAML vs Reptile'
recipes:
- name: supervised
  id: dsl
  label: DSL
- name: maml
  label: first-order MAML, then DSL
- name: meta_init
  label: Reptile (Algorithm 1)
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
compare:
- treated: meta_init
  baselines:
  - dsl
  - maml
overrides:
  preset: bench
