# @package _global_
# Table 5 (He & Hu): all losses (L_pose + L_proj + L_len + L_dir; + L_wass in stage III),
# at each stage (one run tests stages I, II and III): the default loss weights.
#   python -m handpose.train +experiment=table5/all
defaults:
  - override /rules: paper
stages: [prior, generator, adversarial]
reuse_stages: true
