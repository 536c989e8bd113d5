# @package _global_
# A grid over the bone-loss weights for the basic sweeper (every combination, one job each, run in order):
#   python -m handpose.train -m +sweep=lambda_grid
#   python -m handpose.train -m +sweep=lambda_grid +experiment=smoke stages=[prior]      # tiny, for a try
# Each job writes its summary.json (overrides, status, every stage's test EPE/AUC) under
# outputs/multiruns/<time>/<job>; `python -m handpose.report outputs/multiruns/<time>` tabulates them. A failing
# job is recorded as failed (summary.json `status`, `error`, error.txt) and the grid goes on.
# Override a row from the command line: `hydra.sweeper.params.loss.lambda_len=0.001,0.1` is refused by Hydra;
# give it as a plain sweep override instead (`loss.lambda_len=0.001,0.1`), which replaces this file's values.
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      loss.lambda_len: 0.0,0.01,0.05
      loss.lambda_dir: 0.0,0.1,0.5
