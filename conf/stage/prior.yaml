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
  # departure: the paper's Adam 1e-3 (rules=paper sets it), given for a batch it does not state; the CPU default's
  # batch of 64 takes it times sqrt(2) (the square-root rule for Adam, from the batch of 32 it was tuned at)
  lr: 1.41e-3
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
  # departure: the paper trains 100 epochs (paper_resnet50 does). The CPU default gives stage I 20 epochs of batches
  # of 64 (then 2 + 2): the prior underfits and learns faster at its rate than the later stages at 1e-4. 14 + 2 + 2
  # epochs of batches of 32 took about as long (budget=cpu_b32); in bf16, a batch of 64 trains 1.4 x as many images
  # a second, and the 20 epochs end lower in every stage over three seeds (docs/benchmark.md).
  max_epochs: 20
# Metric that selects this stage's best checkpoint (lower is better).
monitor: val/epe
max_batches: null
# Checkpoint tested and handed to the next stage: best (lowest `monitor`; departure, steadier on a short CPU budget)
# or last (the model after the last epoch, which the paper reports; every paper_* experiment sets it).
select: best
