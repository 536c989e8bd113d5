# The checkpoint folders are set per stage by the entry point: RUN/<stage>/checkpoints/{best,last}.ckpt.
# best.ckpt: the weights of the lowest `monitor` (weights only: nothing resumes from it).
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  filename: best
  mode: min
  save_top_k: 1
  save_weights_only: true
  save_last: false
  auto_insert_metric_name: false
# last.ckpt: the full training state after every epoch (optimiser, schedules, loops) for resume_from; a finished
# stage deletes it or keeps its weights only (keep_checkpoints=selected), or keeps it whole (keep_checkpoints=all).
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  save_top_k: 0
  save_last: true
progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
