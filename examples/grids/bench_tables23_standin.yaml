# Tables 2 and 3 from a pretrained encoder, the paper's main setting: as bench_tables23.yaml, with
# each encoder initialised from the locally made ImageNet stand-in (model.pretrained_path=standin:
# classification of separately generated 2D images, docs/standin.md), made once and cached.
#
#   depth-recipes ablate examples/grids/bench_tables23_standin.yaml --out docs/grids/bench_tables23_standin --workers 2
name: "Tables 2-3 (bench protocol): meta-initialization vs DSL, stand-in pretrained encoders"
description: >-
  As the random-init grid, every encoder initialised from the ImageNet stand-in.
recipes:
  - {name: supervised, id: dsl, label: DSL}
  - {id: dsl_matched, label: "DSL, compute-matched", match: meta_init}
  - {name: meta_init, label: "+Meta (Algorithm 1)"}
# ResNet-18 only, for machine time: the other encoder that learns on this protocol, ResNet-34
# (docs/results.md, "A second encoder"), is in bench_tables23.yaml from random initialisation; a
# grid of its own stand-in would add `depth-recipes pretrain-encoder --encoder resnet34` and 15 cells.
encoders: [resnet18]
train: [synthetic/hm3d]
test: [synthetic/hm3d, synthetic/va, synthetic/nyu, synthetic/replica]
seeds: [0, 1, 2, 3, 4]
overrides:
  preset: bench
  model.pretrained_path: standin
