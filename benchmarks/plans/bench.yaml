# `vio bench`'s default sequences as a plan: `vio batch benchmarks/plans/bench.yaml --out bench-batch`.
# bench:NAME resolves (and renders, cached in ~/.cache/vio) the named sequences of `vio bench`;
# the SE(3)-aligned ATE and the 1 m RPE are bench's headline numbers.
sequences: [bench:synth-60, bench:semireal-v101-60]
eval:
  align: se3
  rpe: [{delta: 1.0, unit: m}, {delta: 1.0, unit: s}]
