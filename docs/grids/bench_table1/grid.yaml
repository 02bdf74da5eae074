name: 'Table 1 (bench protocol): meta-only vs DSL, low and high scene variety'
recipes:
- name: supervised
  id: dsl
  label: DSL
- id: dsl_matched
  label: DSL, compute-matched
  match: meta_only
- name: meta_only
  label: Meta-only
encoders:
- resnet18
train:
- synthetic/replica
- synthetic/hm3d
test:
- synthetic/va
- synthetic/nyu
seeds:
- 0
- 1
- 2
- 3
- 4
overrides:
  preset: bench
  data.options:
    synthetic/replica:
      views_per_environment: 200
