# Stage I: the hand-model module alone (paper: 100 epochs, Adam 1e-3). The default budget is sized for a 2-core
# CPU; on a GPU use `stage.prior.trainer.max_epochs=100`.
module:
  _target_: handpose.stages.PriorStage
  hand_model: ${hand_model}
  backbone: ${model.backbone}
  weights: ${model.weights}
  head_hidden: ${model.head_hidden}
  dropout: ${model.dropout}
  image_size: ${data.image_size}
  scale_factor: ${data.scale_factor}
  lambda_pose: ${loss.lambda_pose}
  lambda_proj: ${loss.lambda_proj}
  lambda_len: ${loss.lambda_len}
  lambda_dir: ${loss.lambda_dir}
  lr: 1.0e-3           # the paper: Adam 1e-3 in stage I
  weight_decay: 0.0
  scheduler: cosine   # departure: the paper keeps the LR fixed (scheduler: none, as paper_* set)
  warmup_epochs: 0.0   # epochs of linear LR warm-up before the cosine (which then steps per batch)
  eval_protocols: ${data.eval_protocols}
  headline_protocol: ${data.protocol}
  thresholds: ${data.thresholds}
  thresholds_2d: ${data.thresholds_2d}
  channels_last: true
  small_map_wgrad: ${model.small_map_wgrad}
  init_rotation: ${model.init_rotation}
  rotation: ${model.rotation}
  lambda_readout: ${loss.lambda_readout}
# Overrides merged onto the trainer config for this stage.
trainer:
  # departure: the paper trains 100 epochs (paper_resnet50 does). Of the CPU default's 18 epochs stage I gets 14
  # (then 2 + 2): the prior underfits and learns faster at its 1e-3 than the later stages at 1e-4; in the same time
  # as 10 + 4 + 4 the final stage ends 1.2 mm lower over three seeds (docs/benchmark.md; budget=cpu_10_4_4: the old
  # split).
  max_epochs: 14
# Metric that selects this stage's best checkpoint (lower is better).
monitor: val/epe
max_batches: null
# Checkpoint tested and handed to the next stage: best (lowest `monitor`; departure, steadier on a short CPU budget)
# or last (the model after the last epoch, which the paper reports; every paper_* experiment sets it).
select: best
