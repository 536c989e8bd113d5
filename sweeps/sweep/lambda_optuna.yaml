# @package _global_
# An Optuna search (TPE, hydra-optuna-sweeper) over the loss weights, minimising the validation EPE that
# `python -m handpose.train` returns (the last stage's best val/epe, mm):
#   python -m handpose.train -m +sweep=lambda_optuna
#   python -m handpose.train -m +sweep=lambda_optuna +experiment=smoke stages=[prior] hydra.sweeper.n_trials=2
# Trials are asked n_jobs at a time (run one after another by the basic launcher). A trial that crashes or
# diverges (a non-finite loss stops its stage) is recorded in its summary.json (status failed, the reason) and told
# to the study as failed; the search stops only when more than max_failure_rate of one batch of n_jobs trials fail.
# Results: optimization_results.yaml (best_params, best_value) in the sweep folder, and
# `python -m handpose.report outputs/multiruns/<time>` for every trial.
defaults:
  - override /hydra/sweeper: optuna
hydra:
  mode: MULTIRUN
  sweeper:
    direction: minimize
    study_name: lambda_optuna
    storage: null          # in memory; a sqlite URL (needs sqlalchemy<2) keeps the study
    n_trials: 20
    n_jobs: 4
    max_failure_rate: 0.5
    sampler:
      seed: 123
    params:
      loss.lambda_proj: tag(log, interval(0.01, 1.0))
      loss.lambda_len: tag(log, interval(0.001, 0.1))
      loss.lambda_dir: tag(log, interval(0.01, 1.0))
