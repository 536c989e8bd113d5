# @package _global_
# budget=cpu_long: the embedded default with three times stage I's epochs (30 + 4 + 4), about 35 minutes on a 2-core
# CPU. Stage I underfits the default's 10 epochs (its training error equals its validation error and still falls);
# at 30 it reaches 0.40 x the mean-pose baseline on the control labels (27.4 mm against 35.4 at 10 epochs, one seed;
# docs/benchmark.md), where the annotation convention's cost on the prior is large enough for the refinement to act.
#   python -m handpose.train budget=cpu_long
stage:
  prior:
    trainer: {max_epochs: 30}
