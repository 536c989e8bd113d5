# @package _global_
# Table 4 (He & Hu): stage III with the multi-source critic (image feature + pose + KCS bone features). Both rows share stages I-II (reuse_stages).
#   python -m handpose.train +experiment=table4/multi
defaults:
  - override /rules: paper
stages: [prior, generator, adversarial]
reuse_stages: true
model:
  critic: multi
