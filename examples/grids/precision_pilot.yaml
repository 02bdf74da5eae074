# The protocol's precision, decided by a paired check (issue 33, item 3): DSL and meta_init under
# preset=bench in fp32 and in bf16 autocast, 5 seeds paired by seed, scored on the synthetic
# presets' validation split (data.test_split: val; never the test sets). bf16 is adopted for the
# bench protocol only if its paired AbsRel difference is within ±2 % with its interval inside ±3 %.
# Its interval is the paired-t 95 % interval (docs/protocol.md, "The statistics"); with it neither
# method meets the rule at 5 seeds (DSL's reaches -4.0 % on Replica), so the protocol stays fp32.
#
#   depth-recipes ablate examples/grids/precision_pilot.yaml --out runs/precision_pilot --workers 2
name: "Precision pilot (bench protocol, val split): fp32 vs bf16 autocast"
description: >-
  DSL (5 supervised epochs) and meta_init (1 meta epoch, then 5 supervised epochs) from random
  initialisation, each in fp32 and under bf16 autocast (fp32 master weights, fp32 evaluation),
  paired by seed; 2,048 HM3D-stand-in images at 48 x 48, validation rooms of every test preset.
methods:
  - name: supervised
    id: dsl
    label: DSL
    variants:
      fp32: {label: "DSL, fp32", precision: fp32}
      bf16: {label: "DSL, bf16", precision: bf16}
  - name: meta_init
    label: "+Meta"
    variants:
      fp32: {label: "+Meta, fp32", precision: fp32}
      bf16: {label: "+Meta, bf16", precision: bf16}
encoders: [resnet18]
train: [synthetic/hm3d]
test: [synthetic/hm3d, synthetic/va, synthetic/nyu, synthetic/replica]
seeds: [0, 1, 2, 3, 4]
overrides:
  preset: bench
  data.test_split: val
compare:
  - {treated: dsl-bf16, baselines: [dsl-fp32]}
  - {treated: meta_init-bf16, baselines: [meta_init-fp32]}
