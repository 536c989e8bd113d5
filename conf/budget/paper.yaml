# @package _global_
# budget=paper: He & Hu's size on one GPU — ResNet-50 at 224 px, 100 epochs per stage, the official MANO hand model
# (https://mano.is.tue.mpg.de; the licence forbids shipping it: pass hand_model.path=/path/to/MANO_RIGHT.pkl). The
# batch size is ours (the paper gives none). Combine with any experiment:
#   python -m handpose.train +experiment=table3/fc_critic budget=paper data=stb data.root=/data/STB \
#       hand_model.path=/path/to/mano_v1_2/models/MANO_RIGHT.pkl
defaults:
  - override /hand_model: mano
  - override /model: resnet50
  - override /trainer: gpu
data:
  image_size: 224
  batch_size: 64       # the paper gives no batch size
  num_workers: 8
stage:
  prior:
    trainer: {max_epochs: 100}
  generator:
    trainer: {max_epochs: 100}
  adversarial:
    trainer: {max_epochs: 100}
