# The supplement's baselines on the benchmark protocol (one encoder: ResNet-18): simple
# pretraining in its three (lr, weight decay) variants and gradient accumulation (settings 1 and 2,
# 4 and 8 steps), each a first stage as long as the meta stage, beside DSL and meta_init. Its test
# sets are the random-init Tables 2-3 grid's, so its DSL, compute-matched DSL and meta_init cells
# are that grid's ResNet-18 cells (the same configs): copy them into OUT/cells and only the
# baselines' 35 cells train.
#
#   depth-recipes ablate examples/grids/bench_baselines.yaml --out docs/grids/bench_baselines --workers 2
name: "Supplement (bench protocol): pretraining and gradient accumulation baselines"
recipes:
  - {name: supervised, id: dsl, label: DSL}
  - name: pretrain
    variants:
      lr1e-3_wd0.1: {label: "pretrain (1e-3, 0.1)", pretrain.lr: 1.0e-3, pretrain.weight_decay: 0.1}
      lr3e-4_wd0.1: {label: "pretrain (3e-4, 0.1)", pretrain.lr: 3.0e-4, pretrain.weight_decay: 0.1}
      lr3e-4_wd0.01: {label: "pretrain (3e-4, 0.01)", pretrain.lr: 3.0e-4, pretrain.weight_decay: 0.01}
  - name: grad_accum
    variants:
      s1_4: {label: "grad-accum S1, 4 steps", grad_accum.setting: 1, grad_accum.steps: 4}
      s2_4: {label: "grad-accum S2, 4 steps", grad_accum.setting: 2, grad_accum.steps: 4}
      s1_8: {label: "grad-accum S1, 8 steps", grad_accum.setting: 1, grad_accum.steps: 8}
      s2_8: {label: "grad-accum S2, 8 steps", grad_accum.setting: 2, grad_accum.steps: 8}
  - {id: dsl_matched, label: "DSL, compute-matched", match: meta_init}
  - {name: meta_init, label: "+Meta (Algorithm 1)"}
encoders: [resnet18]
train: [synthetic/hm3d]
test: [synthetic/hm3d, synthetic/va, synthetic/nyu, synthetic/replica]
seeds: [0, 1, 2, 3, 4]
error_variance: true
compare:
  - treated: meta_init  # against every other row
overrides:
  preset: bench
