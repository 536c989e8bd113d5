# @package _global_
# budget=synthetic_gpu: the embedded benchmark (the embedded hand model, synthetic renders, either label convention)
# at one GPU's size, with nothing to download. It asks the question the CPU budgets cannot answer (docs/benchmark.md):
# with a prior far better than 10-30 CPU epochs make it, does the deformation remove most of the gap the annotation
# convention opens? Ten times the default's renders at twice the resolution (256 px renders, 128 px crops), 50 + 20 +
# 10 epochs; the direct-regression control follows stage I. Not run yet on a GPU: no measured time or EPE.
#   python -m handpose.train budget=synthetic_gpu                  # one run, annotated labels
#   bash benchmarks/fidelity_table.sh                              # both conventions + direct, 3 seeds, the table
defaults:
  - override /trainer: gpu
data:
  reader_options:
    image_size: 256       # renders (a new cache beside the default's 128 px one)
  num_samples: {train: 30000, val: 1000, test: 1000}
  image_size: 128         # crops fed to the network (the paper: 224)
  batch_size: 64          # the paper gives no batch size
  eval_batch_size: 128
  num_workers: 8
stage:
  prior:
    trainer: {max_epochs: 50}
  generator:
    trainer: {max_epochs: 20}
  adversarial:
    trainer: {max_epochs: 10}
