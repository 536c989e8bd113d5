# @package _global_
# Table 1 (He & Hu), column Dexter+Object (Sridhar et al. 2016): a test-only dataset (fingertips only, tip-centroid
# alignment). The paper does not say what this column's model was trained on; it is trained here on STB + RHD
# (data=stb_rhd), the common choice in the hand-pose literature, and every stage is then also tested on dexter_object
# (the run's `test_data`): results in summary.json (`extra_tests`) and in each stage folder
# (`test_results_dexter_object.json`).
#   python -m handpose.train +experiment=table1/dexter_object data.root=/data/STB \
#       'data.mix=[{name: rhd, root: /data/RHD_published_v2, split: train, reader_options: {hands: both}}]' \
#       test_data.dexter_object.root=/path/to/dexter_object hand_model.path=/path/to/MANO_RIGHT.pkl
defaults:
  - /data@test_data.dexter_object: dexter_object
  - override /rules: paper
  - override /data: stb_rhd
  - override /hand_model: mano
test_data:
  dexter_object:
    image_size: ${data.image_size}   # crops as the model was trained
    num_samples: ${data.num_samples}
