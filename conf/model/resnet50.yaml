# Encoder + MANO regressor. Random initialisation (the paper's setting); set weights=IMAGENET1K_V1 only if the
# torchvision file is already in your torch hub cache (nothing is downloaded here).
backbone: resnet50   # the paper's encoder
weights: null
head_hidden: 1024
dropout: 0.0
# Encoder convolutions whose output map has at most this many positions (H x W) compute their weight gradient as
# one matrix product on the CPU in fp32: the same gradient as the library's (to float rounding); on the 2 x 2 maps
# of the last block at 64 px crops about 5x faster than oneDNN's kernel (the convolution's forward + backward 2-2.5x);
# 0 keeps the library's kernel everywhere.
small_map_wgrad: 4
# Where the MANO regressor's global rotation starts when a stage trains from scratch (stage I; the direct control's
# head starts at the same pose): identity (the hand model's own frame) or data (the mean orientation of the training
# set's 3D hands). The paper does not say.
init_rotation: identity
# How the MANO regressor makes the global rotation: readout (the regressor also reads the 21 root-relative joints out
# directly, supervised with L_pose at loss.lambda_readout, and the rotation is the one that turns the mean hand's
# palm onto the read-out's: stage I 2.5 mm lower at the default's budget, docs/benchmark.md) or 6d (a 6D output, Zhou
# et al. 2019: the paper's kind of regressor, which outputs MANO's rotation itself; rules=paper selects it).
rotation: readout   # departure: the paper's regressor outputs the rotation (6d)
# Stage II deformation: "gcn" (residual graph network, the paper) or "fc" (ablation).
deformation: gcn
# The frame the deformation works in: camera (the prior's output as it is) or hand (turned by the prior's global
# rotation, so an offset fixed on the hand is one set of numbers for every view). The paper does not say.
deformation_frame: camera
# Encoder stages (layer1 ... layer4) whose maps the deformation also reads at each joint, where the prior puts it
# in the crop (pixel-aligned features, not in the paper: its Eq. 5 gives every node the same global feature); [] =
# the paper's input.
joint_features: []
deformation_options:
  hidden: 128
  num_blocks: 4
  feature_reduce: 64   # departure: the paper concatenates F itself at every node (Eq. 5; null, as paper_* set)
  norm: batch
  coord_scale_mm: 100.0
  output_norm: true   # departure: one normalisation before the zero-initialised output layer (steadier start)
  node_identity: false   # true: a one-hot joint index at every node (not in the paper; no better: docs/benchmark.md)
  self_weight: false   # true: the GCN's self-loops with their own weight (SemGCN's layer; not in the paper)
  directed: false   # true: the GCN's edges to a joint's children with their own weight (ST-GCN's partition; not in the paper)
  pose_context: false   # true: the whole prior pose at every node, beside the image feature (not in the paper)
# Stage III critic: "multi" (image feature + pose + KCS, the paper) or "single" (pose only, ablation).
critic: multi
critic_options:
  hidden: 256
  kcs_hidden: 512
  feature_hidden: 256
  coord_scale_mm: 100.0
