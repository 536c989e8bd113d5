# @package _global_
# Table 4 (He & Hu): stage III with the single-source critic (the pose alone). Both rows share stages I-II (reuse_stages).
#   python -m handpose.train +experiment=table4/single
defaults:
  - override /rules: paper
stages: [prior, generator, adversarial]
reuse_stages: true
model:
  critic: single
