# @package _global_
# budget=cpu_b32: the CPU default as it was until 2026-12-24: batches of 32 at stage I's Adam 1e-3, 14 + 2 + 2
# epochs (since 2026-12-25 batches of 64 at 1.41e-3, 20 + 2 + 2, about the same minutes in bf16). The three-seed
# tables of docs/benchmark.md dated 2026-12-23 (late) and 2026-12-24 were measured at this size (the earlier ones and
# the committed tables of docs/results at budget=cpu_10_4_4); this budget reproduces them:
#   python -m handpose.train budget=cpu_b32
#   bash benchmarks/run_tables.sh budget=cpu_b32
data:
  batch_size: 32
stage:
  prior:
    module: {lr: 1.0e-3}
    trainer: {max_epochs: 14}
