# @package _global_
# Table 3 (He & Hu), row 4: GCN deformation with the critic (stages I-III; the pipeline itself). The row's test EPE is its last stage's.
# All four rows share stage I (and rows 1-2, 3-4 share stage II): run them in order and each reuses what the
# previous ones trained (reuse_stages).
#   python -m handpose.train +experiment=table3/gcn_critic
defaults:
  - override /rules: paper
stages: [prior, generator, adversarial]
reuse_stages: true

