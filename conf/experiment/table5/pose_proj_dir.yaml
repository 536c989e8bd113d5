# @package _global_
# Table 5 (He & Hu): L_pose + L_proj + L_dir, at each stage (one run tests stages I, II and III).
#   python -m handpose.train +experiment=table5/pose_proj_dir
defaults:
  - override /rules: paper
stages: [prior, generator, adversarial]
reuse_stages: true
loss:
  lambda_len: 0.0
