# @package _global_
# The paper's setting and budget in one name: rules=paper (fixed Adam 1e-3 / 1e-4 / 1e-4, F at every GCN node,
# last-epoch model) with budget=paper (official MANO, ResNet-50 at 224 px, 100 epochs per stage, one GPU). Needs the
# MANO file (https://mano.is.tue.mpg.de; the licence forbids redistribution) and a dataset:
#   python -m handpose.train +experiment=paper_resnet50 data=stb data.root=/data/STB \
#       hand_model.path=/path/to/mano_v1_2/models/MANO_RIGHT.pkl
# The same as `+experiment=table2/stages budget=paper`.
defaults:
  - override /rules: paper
  - override /budget: paper
