# Tables 2 and 3 on the benchmark protocol (preset=bench, docs/results.md): Algorithm 1
# (meta_init: one Reptile epoch, then DSL) against DSL and against DSL compute-matched to
# meta_init's two stages, from random initialisation, intra-dataset (HM3D -> HM3D) and zero-shot
# (HM3D -> VA, NYU, Replica). Paired by seed: seeds 0-4 for both encoders, and ResNet-18's
# seeds 5-9 (the cells: list below). The protocol was fixed by pilots on the synthetic "val"
# split before this grid ran.
#
# How many seeds (the rule, fixed before seeds 5-9 ran). A comparison answers when its paired-t
# 95 % interval of the mean AbsRel difference excludes 0 or the paper's Δ (ConvNeXt-base,
# HM3D -> VA -7.4 %, -> NYU -4.3 %, -> Replica -12.7 %). From seeds 0-4 (mean m and spread s of
# the paired differences, in % of the baseline; `python examples/seeds_needed.py
# docs/grids/bench_tables23/results.csv meta_init dsl`, then `dsl_matched`), n_plug is the
# fewest pairs at which t(0.975, n-1) * s / sqrt(n) < max(|m|, |m - paper's Δ|), n_power the
# fewest at which the paired t-test detects that difference with 80 % power:
#
#   zero-shot AbsRel            vs DSL: m     s   n_plug n_power   vs compute-matched: m     s   n_plug n_power
#   ResNet-18 HM3D -> VA            +0.7   6.6      6      8                       +3.4   5.4      4      5
#   ResNet-18 HM3D -> NYU           +4.6  12.4     10     18                      +12.4  15.2      6      9
#   ResNet-18 HM3D -> Replica       +5.6  16.9      6      9                      +17.9  20.3      5      6
#   ResNet-34 HM3D -> VA            +0.9   2.5      3      3                       +2.4   1.5      3      3
#   ResNet-34 HM3D -> NYU           +2.7   5.9      6      8                       +7.3   7.7      5      6
#   ResNet-34 HM3D -> Replica       +3.8   6.5      3      4                       +9.2  10.1      4      4
#
# So ResNet-18 runs to n = 10 (the largest n_plug of its zero-shot comparisons; 80 % power on
# all of them takes 18). ResNet-34 stays at 5: its largest n_plug is 6 (HM3D -> NYU vs DSL),
# one seed more, and the CPU goes to ResNet-18 first. CPU cost per cell, one thread, two cells at
# a time on a 2-core machine: ResNet-18 DSL ~420 s, compute-matched DSL ~790 s, +Meta ~800 s
# (~2,000 s of one core per seed); ResNet-34 ~1.3x that. Seeds 5-9 of ResNet-18 are ~2.8 h of
# one core, ~1.4 h of two idle cores; with the cores shared, the budget of ~2 h gives 3-5 of
# them. The cells are listed seed by seed, so a run cut short still has every method of its
# first seeds; it resumes with the same command, and whatever has finished is what the tables
# report (n per row).
#
# What ran: seeds 5-9 were started from a worktree at commit 973a23c (one worker, one thread, 2 cores
# shared with other work). Seed 5 finished all three methods (DSL 1,411 s, compute-matched DSL
# 2,786 s, +Meta 1,471 s of wall time) and is archived; seeds 6-9 were cut by the CPU budget
# (their cells stay listed and resume with the command below). So ResNet-18's rows pair 6 seeds,
# ResNet-34's 5. At n = 6 the paired-t intervals exclude the paper's Δ on VA and Replica; NYU's
# still covers both 0 and -4.3 % (n_plug: 10 from seeds 0-4, 8 from seeds 0-5).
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
# ResNet-18's seeds 5-9 (the rule above), seed by seed.
cells:
  - {method: dsl, encoder: resnet18, seed: 5}
  - {method: dsl_matched, encoder: resnet18, seed: 5}
  - {method: meta_init, encoder: resnet18, seed: 5}
  - {method: dsl, encoder: resnet18, seed: 6}
  - {method: dsl_matched, encoder: resnet18, seed: 6}
  - {method: meta_init, encoder: resnet18, seed: 6}
  - {method: dsl, encoder: resnet18, seed: 7}
  - {method: dsl_matched, encoder: resnet18, seed: 7}
  - {method: meta_init, encoder: resnet18, seed: 7}
  - {method: dsl, encoder: resnet18, seed: 8}
  - {method: dsl_matched, encoder: resnet18, seed: 8}
  - {method: meta_init, encoder: resnet18, seed: 8}
  - {method: dsl, encoder: resnet18, seed: 9}
  - {method: dsl_matched, encoder: resnet18, seed: 9}
  - {method: meta_init, encoder: resnet18, seed: 9}
