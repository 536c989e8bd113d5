# The paper's loss weights: L = L_pose + λ_proj L_proj + λ_len L_len + λ_dir L_dir + λ_wass L_wass
# (3D terms in mm, 2D in crop pixels).
lambda_pose: 1.0
lambda_proj: 0.1
lambda_len: 0.01
lambda_dir: 0.1
lambda_wass: 0.01
# Not in the paper: with model.rotation=readout, the weight of L_pose on the regressor's read-out joints.
lambda_readout: 1.0
