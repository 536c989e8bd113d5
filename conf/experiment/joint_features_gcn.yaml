# @package _global_
# The paper's kind of deformation, a residual GCN, with what the embedded benchmark showed it lacks
# (docs/benchmark.md, "The GCN's layer: a joint's parent, its children and itself on weights of their own"): every
# graph convolution with its own weights for the self-loops and for a joint's children (SemGCN's self-loop weight,
# Zhao et al. CVPR 2019; with it ST-GCN's spatial partition, Yan et al. AAAI 2018), the encoder's layer2 and layer3
# maps read where the prior puts each joint, and the deformation at Adam 1e-3 in stages II and III (the encoder and
# head stay at the stages' 1e-4). Four departures from the paper: two weights Kipf's layer does not have, the joint
# features beside Eq. 5's global feature, and 1e-3 for the paper's 1e-4. The FC row (+experiment=joint_features_fc)
# stays 0.3 mm ahead of it; the default keeps the paper's GCN and inputs.
#   python -m handpose.train +experiment=joint_features_gcn                 # all three stages
#   python -m handpose.train +experiment=joint_features_gcn "stages=[generator,adversarial]" init_from=RUN/prior/checkpoints/best.ckpt
model:
  deformation: gcn
  joint_features: [layer2, layer3]
  deformation_options:
    self_weight: true
    directed: true
stage:
  generator:
    module: {deformation_lr: 1.0e-3}
  adversarial:
    module: {deformation_lr: 1.0e-3}
