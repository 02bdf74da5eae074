# Table 1 on the benchmark protocol: meta-only Reptile (as many epochs as DSL) against DSL and
# against DSL compute-matched to it (its epochs count L = 4 times), on low (Replica: 14 rooms) and
# high (HM3D: 256 rooms) scene variety, both 2,048 images, tested zero-shot on VA and NYU.
#
#   depth-recipes ablate examples/grids/bench_table1.yaml --out docs/grids/bench_table1 --workers 2
name: "Table 1 (bench protocol): meta-only vs DSL, low and high scene variety"
recipes:
  - {name: supervised, id: dsl, label: DSL}
  - {id: dsl_matched, label: "DSL, compute-matched", match: meta_only}
  - {name: meta_only, label: "Meta-only"}
# ResNet-18 only, for machine time: the other encoder that learns on this protocol, ResNet-34
# (docs/results.md, "A second encoder"), is in bench_tables23.yaml, which the paper asks of two.
encoders: [resnet18]
train: [synthetic/replica, synthetic/hm3d]
test: [synthetic/va, synthetic/nyu]
seeds: [0, 1, 2, 3, 4]
overrides:
  preset: bench
  data.options:
    synthetic/replica: {views_per_environment: 200}  # 14 train rooms: 2,800 views, the first 2,048 used
