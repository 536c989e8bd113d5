# @package _global_
# The direct-regression control for the stage table: the stage-I ResNet regressing the 21 root-relative joints
# directly with L_pose only, on the same data, crops, augmentation, epochs and optimiser as stage I (He & Hu compare
# their stages against such a baseline). Its test_results.json sits next to the other stages'.
#   python -m handpose.train +experiment=direct_regression
# With other experiments (data, model, budget), list them first: `'+experiment=[smoke,direct_regression]'`; the
# control takes stage I's optimiser, schedule, epochs and checkpoint rule from whatever they set.
stages: [direct]
