# A 3 sequences x 3 variants x 3 seeds report on the first 10 s of each sequence:
#   vio batch benchmarks/plans/report-3x3x3.yaml --out batch-3x3x3
# The grid expands the one variant over three feature budgets; the paired comparison is
# 150 features against the default 240.
sequences: [bench:synth-30, bench:synth-60-seed1, bench:semireal-v101-60]
seconds: 10
variants:
  features: {}
grid: {frontend.max_features: [240, 150, 400]}
seeds: [0, 1, 2]
compare: [features/max_features=240, features/max_features=150]
