# Tables 2 and 3 on the benchmark protocol (preset=bench, docs/results.md): Algorithm 1
# (meta_init: one Reptile epoch, then DSL) against DSL and against DSL compute-matched to
# meta_init's two stages, from random initialisation, intra-dataset (HM3D -> HM3D) and zero-shot
# (HM3D -> VA, NYU, Replica). 5 seeds, paired by seed. The protocol was fixed by pilots on the
# synthetic "val" split before this grid ran.
#
#   depth-recipes ablate examples/grids/bench_tables23.yaml --out docs/grids/bench_tables23 --workers 2
name: "Tables 2-3 (bench protocol): meta-initialization vs DSL, random init"
description: >-
  meta_init (1 meta epoch of L = 4 inner SGD steps at the piloted alpha, then 5 supervised
  epochs) against DSL (5 epochs) and DSL for as many gradient steps and images (1 x 4 + 5 = 9
  epochs); 2,048 HM3D-stand-in images at 48 x 48.
recipes:
  - {name: supervised, id: dsl, label: DSL}
  - {id: dsl_matched, label: "DSL, compute-matched", match: meta_init}
  - {name: meta_init, label: "+Meta (Algorithm 1)"}
# Two encoders: ResNet-18 and ResNet-34. The others piloted (ConvNeXt-atto in five settings,
# RegNetX-200MF, MobileNetV3-Large) stay above 0.85x the constant on the validation split's NYU
# (docs/results.md, "A second encoder"); cells of theirs would compare constants. ResNet-34 runs
# the protocol as fixed for ResNet-18 (alpha included); its pilot: examples/pilot_bench.py --bench.
encoders: [resnet18, resnet34]
train: [synthetic/hm3d]
test: [synthetic/hm3d, synthetic/va, synthetic/nyu, synthetic/replica]
seeds: [0, 1, 2, 3, 4]
overrides:
  preset: bench
