# @package _global_
# The training rules He & Hu state (`rules=paper`; every experiment under experiment/table*/ selects them): Adam at
# fixed learning rates (I 1e-3, II 1e-4, III 1e-4, no schedule), the regressor's own output for MANO's global
# rotation, the image feature F itself concatenated at every GCN node (Eq. 5, no projection), and the model after the
# last epoch as the one tested and handed on. The size of a
# run (encoder, crop, epochs, hand model) is the budget's business (budget=cpu | paper | smoke). What still departs
# from the paper is marked `departure` on its config line and listed in README.md, "Departures from the paper" (here:
# output_norm in conf/model, critic betas and clipping in conf/stage/adversarial.yaml, bf16 autocast in
# conf/trainer/default.yaml).
model:
  rotation: 6d             # the regressor outputs MANO's global rotation (the default reads it from joints read out)
  joint_features: []       # the global feature only at every node (Eq. 5), no features read at the joints
  deformation_options:
    feature_reduce: null   # F (the encoder's pooled feature) itself at every node, as Eq. 5
stage:
  prior:
    module: {lr: 1.0e-3, scheduler: none}
    select: last
  generator:
    module: {lr: 1.0e-4, scheduler: none}
    select: last
  adversarial:
    module: {lr: 1.0e-4, critic_lr: 1.0e-4, scheduler: none}
    select: last
