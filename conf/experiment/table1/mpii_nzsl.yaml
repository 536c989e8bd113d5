# @package _global_
# Table 1 (He & Hu), column mpii_nzsl — MPII+NZSL (Simon et al. 2017): 2D keypoints only; headline: 2D error in pixels.
# The pipeline (stages I-III) with the paper's rules on the official MANO model:
#   python -m handpose.train +experiment=table1/mpii_nzsl data.root=/path/to/dataset hand_model.path=/path/to/MANO_RIGHT.pkl
# (add budget=paper for the paper's ResNet-50, 224 px, 100 epochs per stage).
defaults:
  - override /rules: paper
  - override /data: mpii_nzsl
  - override /hand_model: mano
