# @package _global_
# Table 1 (He & Hu), column EgoDexter (Mueller et al. 2017): a test-only dataset (fingertips only, tip-centroid
# alignment). The paper does not say what this column's model was trained on; it is trained here on STB + RHD
# (data=stb_rhd), the common choice in the hand-pose literature, and every stage is then also tested on egodexter
# (the run's `test_data`): results in summary.json (`extra_tests`) and in each stage folder
# (`test_results_egodexter.json`).
#   python -m handpose.train +experiment=table1/egodexter data.root=/data/STB \
#       'data.mix=[{name: rhd, root: /data/RHD_published_v2, split: train, reader_options: {hands: both}}]' \
#       test_data.egodexter.root=/path/to/egodexter hand_model.path=/path/to/MANO_RIGHT.pkl
defaults:
  - /data@test_data.egodexter: egodexter
  - override /rules: paper
  - override /data: stb_rhd
  - override /hand_model: mano
test_data:
  egodexter:
    image_size: ${data.image_size}   # crops as the model was trained
    num_samples: ${data.num_samples}
