# Settings every dataset shares; each dataset file starts from these (`defaults: [base, _self_]`).
_target_: handpose.data.datamodule.HandDataModule
name: ???
root: ???
reader_options: {}
# Per-split reader options, merged over reader_options (e.g. RHD: both hands for training, dominant for testing).
split_reader_options: {}
num_samples: null
train_split: train
val_split: val
test_split: test
# Extra training sets: [{name: rhd, root: /data/RHD_published_v2, split: train, reader_options: {hands: both}}]
mix: []
image_size: 128   # departure: the paper crops 224 px (paper_resnet50 does)
scale_factor: 2.2
augment:
  enabled: true
  scale_range: [0.9, 1.1]
  rotation_deg: 30.0
  translation: 0.05
  color_jitter: [0.3, 0.3, 0.3, 0.03]
  blur_prob: 0.1
  noise_std: 0.0
batch_size: 64   # the paper gives none; 64 feeds bf16's matrix units at 64 px crops (docs/performance.md)
eval_batch_size: 64
# Data-loader workers chosen for the machine: 0 (load in the training process) with <= 2 usable cores, else
# min(4, cores // 2) (handpose.utils.hardware). Set a number to choose.
num_workers: ${handpose_workers:4}
# Keep a split's decoded images in memory when all of them fit in this many MiB (per loader process; the default
# run's 3 000 training renders take 141 MiB); larger splits are read from disk every time. 0: always from disk.
image_cache_mb: 512
# The dataset's standard protocol (headline val/epe, test/epe) and every protocol reported at test time.
protocol: root_relative
eval_protocols: [root_relative, root_scale, procrustes, pixel2d]
thresholds: null      # 3D PCK grid in mm; null = 20-50 mm (31 steps); "zimmermann" = linspace(0,50,20)[8:]
thresholds_2d: null   # 2D PCK grid in px; null = 0-30 px
# Joints counted in the error: annotated (all annotated joints) or visible (only visible ones, e.g. RHD's protocol);
# the annotated joints always drive the alignment (root, scale bone, Procrustes fit).
eval_count: annotated
# Fixes the training order and augmentation of every epoch (exactly resumable runs): the run's seed.
seed: ${oc.select:seed,null}
