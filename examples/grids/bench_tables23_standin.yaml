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
# ResNet-18 only. On this protocol no second encoder piloted so far learns to the gates: ConvNeXt-atto
# (five settings), RegNetX-200MF and MobileNetV3-Large stay above 0.85x the constant on the
# validation split's NYU (docs/results.md, "A second encoder"); cells of theirs would compare
# constants. Add one here once a pilot (examples/pilot_bench.py --bench) clears the gates.
encoders: [resnet18]
train: [synthetic/hm3d]
test: [synthetic/hm3d, synthetic/va, synthetic/nyu, synthetic/replica]
seeds: [0, 1, 2, 3, 4]
overrides:
  preset: bench
  model.pretrained_path: standin
