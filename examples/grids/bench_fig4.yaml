# Fig. 4 on the benchmark protocol: first-order MAML prior learning (support/query halves of each
# batch) against Reptile (meta_init), both followed by the same DSL; their meta-stage loss curves
# are in report.html. Its test sets are the random-init Tables 2-3 grid's, so its DSL and Reptile
# cells are that grid's cells (the same configs): copy them into OUT/cells and only the first-order
# MAML cells train.
#
#   depth-recipes ablate examples/grids/bench_fig4.yaml --out docs/grids/bench_fig4 --workers 2
name: "Fig. 4 (bench protocol): first-order MAML vs Reptile"
recipes:
  - {name: supervised, id: dsl, label: DSL}
  - {name: maml, label: "first-order MAML, then DSL"}
  - {name: meta_init, label: "Reptile (Algorithm 1)"}
encoders: [resnet18]
train: [synthetic/hm3d]
test: [synthetic/hm3d, synthetic/va, synthetic/nyu, synthetic/replica]
seeds: [0, 1, 2, 3, 4]
compare:
  - {treated: meta_init, baselines: [dsl, maml]}
overrides:
  preset: bench
