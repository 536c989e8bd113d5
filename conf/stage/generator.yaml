# Stage II: generator (prior + residual GCN deformation) end to end from stage I (paper: 100 epochs, Adam 1e-4).
module:
  _target_: handpose.stages.GeneratorStage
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
  lr: 1.0e-4           # the paper: Adam 1e-4 in stage II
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
  deformation: ${model.deformation}
  deformation_options: ${model.deformation_options}
  freeze_prior: false
  detach_prior: false
  deformation_lr: null   # null = lr (the paper: one rate for the whole generator)
  deformation_frame: ${model.deformation_frame}
  joint_features: ${model.joint_features}
# Overrides merged onto the trainer config for this stage.
trainer:
  max_epochs: 2   # departure: the paper trains 100 epochs (paper_resnet50 does); the CPU default splits 20 + 2 + 2
monitor: val/epe
max_batches: null
# Checkpoint tested and handed to the next stage: best (lowest `monitor`; departure, steadier on a short CPU budget)
# or last (the model after the last epoch, which the paper reports; every paper_* experiment sets it).
select: best
