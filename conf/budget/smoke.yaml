# @package _global_
# budget=smoke: every stage for one epoch on 48 training images of 64 px, in well under a minute (the tests use it;
# `+experiment=smoke` selects it). Real datasets are capped to the same sizes.
data:
  num_samples: {train: 48, val: 16, test: 16}
  image_size: 64
  batch_size: 16
  eval_batch_size: 16
  num_workers: 0
stage:
  prior:
    trainer: {max_epochs: 1}
  generator:
    trainer: {max_epochs: 1}
  adversarial:
    trainer: {max_epochs: 1}
trainer:
  enable_model_summary: false
  log_every_n_steps: 1
