# @package _global_
# budget=cpu_10_4_4: the CPU default as it was split until 2026-12-23, 10 + 4 + 4 epochs (now 14 + 2 + 2, the same
# minutes). The committed tables of docs/results and the three-seed tables of docs/benchmark.md dated before that
# were measured at this split; this budget reproduces them:
#   python -m handpose.train budget=cpu_10_4_4
#   bash benchmarks/run_tables.sh budget=cpu_10_4_4
stage:
  prior:
    trainer: {max_epochs: 10}
  generator:
    trainer: {max_epochs: 4}
  adversarial:
    trainer: {max_epochs: 4}
