# @package _global_
# budget=cpu_b32: the CPU default as it was until 2026-12-24 (late night): batches of 32 at stage I's Adam 1e-3,
# 14 + 2 + 2 epochs (now batches of 64 at 1.41e-3, 20 + 2 + 2, about the same minutes in bf16). The committed tables
# of docs/results and the three-seed tables of docs/benchmark.md dated before that were measured at this size (those
# before 2026-12-23 at budget=cpu_10_4_4); this budget reproduces them:
#   python -m handpose.train budget=cpu_b32
#   bash benchmarks/run_tables.sh budget=cpu_b32
data:
  batch_size: 32
stage:
  prior:
    module: {lr: 1.0e-3}
    trainer: {max_epochs: 14}
