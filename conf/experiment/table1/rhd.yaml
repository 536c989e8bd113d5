# @package _global_
# Table 1 (He & Hu), column rhd — RHD (Zimmermann & Brox 2017): train on both hands, test the dominant hand, visible joints counted; headline: root + ground-truth scale, mm.
# The pipeline (stages I-III) with the paper's rules on the official MANO model:
#   python -m handpose.train +experiment=table1/rhd data.root=/path/to/dataset hand_model.path=/path/to/MANO_RIGHT.pkl
# (add budget=paper for the paper's ResNet-50, 224 px, 100 epochs per stage).
defaults:
  - override /rules: paper
  - override /data: rhd
  - override /hand_model: mano
