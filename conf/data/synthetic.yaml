# The embedded default: hands rendered from the embedded hand model, cached on first use under paths.cache_dir.
defaults:
  - base
  - _self_
name: synthetic
root: ${paths.cache_dir}/synthetic
# Renderer settings (handpose.data.synthetic.SyntheticConfig); changing any of them renders a new cache.
# The defaults are sized for a 2-core CPU: 128 px renders, 64 px crops, viewpoints within ±90° yaw, ±30° pitch
# and ±60° roll of a palm-facing view (uniform rotations: reader_options.viewpoint=uniform).
reader_options:
  # Labels: "annotated" (keypoints as a dataset annotates them: knuckles on the skin, tips at the nail, the wrist at
  # the crease, bone proportions outside the shape space; handpose.data.annotation) or "model" (the hand model's
  # own joints: the control, where the prior can be exact). Same renders for both.
  labels: annotated
  image_size: 128
  seed: 0
  viewpoint: natural   # departure (no real images here): a CPU budget does not learn all rotations (uniform)
  yaw_deg: [-90.0, 90.0]
  pitch_deg: [-30.0, 30.0]
  roll_deg: [-60.0, 60.0]
num_samples: {train: 3000, val: 300, test: 300}
# Crop side = 1.1 × the joints' bounding box (the real datasets keep Boukhayma et al.'s 2.2): at 64 px the hand then
# fills more of the crop. Stage I on the control labels, same budget, one seed, the 6D regressor: 40.01 mm at 2.2,
# 36.51 at 1.6, 35.37 at 1.4 (mean-pose baseline 68.93 mm); with the read-out, three seeds: 1.25 × is 1.05 ± 0.36 mm
# lower than 1.4 ×, and 1.1 × is 0.78 ± 0.22 mm lower than 1.25 × (docs/benchmark.md).
scale_factor: 1.1
image_size: 64   # departure: the paper crops 224 px; 64 px crops fit a 2-core CPU budget
protocol: root_relative
