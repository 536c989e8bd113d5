# @package _global_
# Table 1 (He & Hu), column stb — STB (Zhang et al. 2017), the standard split (train B2-B6, test B1); headline: root + ground-truth scale, mm.
# The pipeline (stages I-III) with the paper's rules on the official MANO model:
#   python -m handpose.train +experiment=table1/stb data.root=/path/to/dataset hand_model.path=/path/to/MANO_RIGHT.pkl
# (add budget=paper for the paper's ResNet-50, 224 px, 100 epochs per stage).
defaults:
  - override /rules: paper
  - override /data: stb
  - override /hand_model: mano
