# Stage III: generator + conditional multi-source critic as a spectrally normalised WGAN (paper: 100 epochs,
# Adam 1e-4). Manual optimisation: the trainer must not clip gradients or accumulate batches (the stage clips).
# Budget in epochs, or in batches with `max_batches` (Lightning's global_step counts n_critic + 1 optimiser steps
# per batch here; the entry point converts).
module:
  _target_: handpose.stages.AdversarialStage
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
  lr: 1.0e-4           # the paper: Adam 1e-4 in stage III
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
  critic: ${model.critic}
  critic_options: ${model.critic_options}
  lambda_wass: ${loss.lambda_wass}
  critic_lr: 1.0e-4    # the paper's stage-III rate, for the critic as well
  critic_betas: [0.5, 0.9]   # departure: the paper gives no betas; WGAN practice (Gulrajani et al. 2017)
  n_critic: 1          # the paper gives no critic/generator step ratio
  gradient_clip: 10.0  # departure: the paper mentions no clipping (a guard against the WGAN's early spikes)
  max_bad_steps: 10
# Its own trainer settings: manual optimisation rejects Trainer-level clipping and accumulation.
trainer:
  max_epochs: 2   # departure: the paper trains 100 epochs (paper_resnet50 does); the CPU default splits 20 + 2 + 2
  gradient_clip_val: null
  accumulate_grad_batches: 1
max_batches: null
monitor: val/epe
# Checkpoint tested and handed to the next stage: best (lowest `monitor`; departure, steadier on a short CPU budget)
# or last (the model after the last epoch, which the paper reports; every paper_* experiment sets it).
select: best
