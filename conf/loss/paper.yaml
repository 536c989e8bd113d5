# The paper's loss weights: L = L_pose + λ_proj L_proj + λ_len L_len + λ_dir L_dir + λ_wass L_wass
# (3D terms in mm, 2D in crop pixels).
lambda_pose: 1.0
lambda_proj: 0.1
lambda_len: 0.01
lambda_dir: 0.1
lambda_wass: 0.01
# Not in the paper: with model.rotation=readout, the weight of L_pose on the regressor's read-out joints. 3 against 1:
# stage I 1.32 ± 0.25 mm lower on the control labels at the default's budget (three seeds, docs/benchmark.md).
lambda_readout: 3.0   # departure: the paper has no read-out (rules=paper: model.rotation=6d, where it is unused)
