# @package _global_
# budget=cpu_10_4_4: the CPU default as it was split until 2026-12-23, 10 + 4 + 4 epochs of batches of 32 (then
# 14 + 2 + 2, the same minutes: budget=cpu_b32). The committed tables of docs/results and the three-seed tables of
# docs/benchmark.md dated before that were measured at this split; this budget reproduces them:
#   python -m handpose.train budget=cpu_10_4_4
#   bash benchmarks/run_tables.sh budget=cpu_10_4_4
defaults:
  - cpu_b32   # batches of 32 at stage I's Adam 1e-3, as measured (the default until 2026-12-24)
  - _self_
stage:
  prior:
    trainer: {max_epochs: 10}
  generator:
    trainer: {max_epochs: 4}
  adversarial:
    trainer: {max_epochs: 4}
