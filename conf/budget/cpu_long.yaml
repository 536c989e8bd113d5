# @package _global_
# budget=cpu_long: the embedded default of 2026-12-23 with 30 epochs of stage I (30 + 4 + 4, batches of 32), about 35
# minutes on a 2-core CPU. Stage I underfits 10 epochs (its training error equals its validation error and still falls);
# at 30 it reaches 0.40 x the mean-pose baseline on the control labels (27.4 mm, one seed, against 36.0 ± 0.9 mm at
# 10 epochs over three; docs/benchmark.md), where the annotation convention costs the prior enough to be corrected.
#   python -m handpose.train budget=cpu_long
# Stages II and III keep the 4 + 4 epochs every cpu_long figure of docs/benchmark.md was measured with.
defaults:
  - cpu_b32   # batches of 32 at stage I's Adam 1e-3, as measured (the default until 2026-12-24)
  - _self_
stage:
  prior:
    trainer: {max_epochs: 30}
  generator:
    trainer: {max_epochs: 4}
  adversarial:
    trainer: {max_epochs: 4}
