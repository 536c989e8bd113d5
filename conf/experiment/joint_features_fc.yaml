# @package _global_
# The best refinement measured on the embedded benchmark (docs/benchmark.md, "Features read at the joints, and the
# GCN's self-loops with their own weight"): the FC deformation in the GCN's place, reading the encoder's layer2 and
# layer3 maps where the prior puts each joint, its deformation at Adam 1e-3 in stages II and III (the encoder and
# head stay at the stages' 1e-4). Three departures from the paper; the default keeps the paper's GCN and inputs.
#   python -m handpose.train +experiment=joint_features_fc                 # all three stages
#   python -m handpose.train +experiment=joint_features_fc "stages=[generator,adversarial]" init_from=RUN/prior/checkpoints/best.ckpt
model:
  deformation: fc
  joint_features: [layer2, layer3]
stage:
  generator:
    module: {deformation_lr: 1.0e-3}
  adversarial:
    module: {deformation_lr: 1.0e-3}
