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
  enable_version_counter: false   # a resumed stage overwrites its best.ckpt, never best-v1.ckpt
# last.ckpt: the full training state after every epoch (optimiser, schedules, loops) for resume=RUN; a finished
# stage deletes it or keeps its weights only (keep_checkpoints=selected), or keeps it whole (keep_checkpoints=all).
# (Written as the newest of a top-1 without monitor: Lightning >= 2.6 writes save_last=true files only beside a
# top-k save, i.e. never per epoch with save_top_k=0.)
last_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  filename: last
  monitor: null
  save_top_k: 1
  save_last: false
  enable_version_counter: false
progress_bar:
  _target_: lightning.pytorch.callbacks.RichProgressBar
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: epoch
