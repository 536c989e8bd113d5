# @package _global_
# Table 3 (He & Hu), row 1: FC deformation, no critic (stages I-II). The row's test EPE is its last stage's.
# All four rows share stage I (and rows 1-2, 3-4 share stage II): run them in order and each reuses what the
# previous ones trained (reuse_stages).
#   python -m handpose.train +experiment=table3/fc
defaults:
  - override /rules: paper
stages: [prior, generator]
reuse_stages: true
model:
  deformation: fc
  deformation_options:   # the paper gives no widths: three hidden layers of 512, no normalisation
    hidden: 512
    num_layers: 3
    norm: none
