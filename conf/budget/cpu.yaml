# @package _global_
# budget=cpu (the default): the size of the embedded default, for a 2-core CPU in about ten minutes. The groups of
# train.yaml already are this size (ResNet-18, 64 px crops, batches of 64, 20 + 2 + 2 epochs, bf16 autocast where the
# CPU has it natively, the embedded hand model); this file changes nothing and exists so that `budget=cpu` scales an
# experiment that selects another budget back down (`+experiment=paper_resnet50 budget=cpu`). Datasets keep their own
# sizes: cap a real dataset with `data.num_samples`.
