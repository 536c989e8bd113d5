# Control (not a stage of the paper): the stage-I ResNet regressing the 21 root-relative joints directly, L_pose only
# (no hand model in the output, no bone losses). Its encoder config, optimiser, schedule, epoch budget and checkpoint
# rule are stage I's, read from `stage.prior` so any experiment that changes stage I changes the control with it.
# Run it with `stages=[direct]` (`+experiment=direct_regression`).
module:
  _target_: handpose.stages.DirectRegressionStage
  hand_model: ${hand_model}   # only sets the head's starting pose (the mean hand, where stage I starts too)
  backbone: ${model.backbone}
  weights: ${model.weights}
  head_hidden: ${model.head_hidden}
  dropout: ${model.dropout}
  image_size: ${data.image_size}
  scale_factor: ${data.scale_factor}
  lambda_pose: ${loss.lambda_pose}
  # Trains only the 2D read-out (a linear head on the detached feature, for the pixel2d protocol); the encoder and
  # the 3D head learn from L_pose alone. 0 freezes the read-out (pixel2d is then meaningless).
  lambda_proj: ${loss.lambda_proj}
  lambda_len: 0.0
  lambda_dir: 0.0
  coord_scale_mm: 100.0   # the head predicts coordinates in units of 100 mm
  lr: ${stage.prior.module.lr}                        # 1e-3 by default
  weight_decay: ${stage.prior.module.weight_decay}
  scheduler: ${stage.prior.module.scheduler}          # cosine by default
  warmup_epochs: ${stage.prior.module.warmup_epochs}   # 0 by default
  eval_protocols: ${data.eval_protocols}
  headline_protocol: ${data.protocol}
  thresholds: ${data.thresholds}
  thresholds_2d: ${data.thresholds_2d}
  channels_last: true
  small_map_wgrad: ${model.small_map_wgrad}
  init_rotation: ${model.init_rotation}
# Stage I's trainer overrides (max_epochs 14 by default). To give the control its own budget, replace the whole
# node: `'stage.direct.trainer={max_epochs: 5}'`.
trainer: ${stage.prior.trainer}
monitor: ${stage.prior.monitor}
max_batches: ${stage.prior.max_batches}
# Which checkpoint is tested: stage I's rule (best or last).
select: ${oc.select:stage.prior.select,best}
