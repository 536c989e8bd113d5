# Root config of `python -m handpose.train`. Every group below is one concern; an experiment is a small diff
# (`+experiment=NAME`, files in experiment/). Stages listed in `stages` run in order, each initialised from the
# previous stage's selected checkpoint (stage.<name>.select: best or last; or `init_from` for the first one).
defaults:
  - _self_
  - paths: default
  - hydra: default
  - data: synthetic
  - hand_model: embedded   # departure: the paper uses the official MANO (hand_model=mano; licensed, not shipped)
  - model: resnet18
  - loss: paper
  - stage@stage.prior: prior
  - stage@stage.generator: generator
  - stage@stage.adversarial: adversarial
  - stage@stage.direct: direct
  - trainer: default
  - logger: default
  - callbacks: default
  - rules: default      # training rules: default (cosine LR, best checkpoint) or paper (He & Hu's fixed rates, last)
  - budget: cpu         # size: cpu (the embedded default) | paper (ResNet-50, 224 px, 100 epochs, MANO) | smoke

# Names the run's folder (outputs/<task_name>/runs/<time>): the experiments given on the command line joined by
# "+", with "@<budget>" when budget= is on the command line (e.g. smoke+table3/fc_critic, table3/fc_critic@paper);
# "train" without experiments. Set it to name runs yourself.
task_name: ${handpose_task:}
# The sweep definitions of the project's top-level sweeps/ folder (`+sweep=lambda_grid`), found from any directory.
hydra:
  searchpath:
    - file://${handpose_root:}/sweeps
# Stages to run, in order (names are keys of `stage`).
stages: [prior, generator, adversarial]
# Checkpoint to initialise the first stage from (e.g. a stage-I best.ckpt when running `stages=[generator]`).
init_from: null
# Continue a killed or failed run where it stopped: `python -m handpose.train resume=RUN` (RUN = the run's folder).
# The run's own config (RUN/.hydra/config.yaml), into the same folder: finished stages are kept, the interrupted one
# continues from its last.ckpt (optimisers, loops and generator states: bit-exact on deterministic settings), then
# the remaining stages. No other overrides with it.
resume: null
# Print everything (progress bars, Lightning's info lines, per-stage test tables, tracebacks); default: one line
# per epoch and the summary table.
verbose: false
seed: 42
# Reuse a stage that an earlier run trained with the same settings: same stage config, data, trainer, seed, the same
# chain of earlier stages and the same code (git commit and uncommitted changes). Rows of the paper's tables that
# share a stage (e.g. Table 3's FC and GCN rows share stage I) then train it once. The index lives under
# ${paths.log_dir}/.stage_index; a reused stage's folder says where its checkpoint came from.
reuse_stages: false
# What a finished stage keeps: "selected" (the checkpoint tested and handed on, weights only, 49-55 MB per stage
# for ResNet-18; last.ckpt with optimiser state exists only while the stage trains, for resume=RUN) or "all"
# (best.ckpt and last.ckpt with optimiser state).
keep_checkpoints: selected
# Extra test sets, {name: data config}: every stage is also tested on each (e.g. table1/dexter_object adds
# `test_data.dexter_object`); results in <stage>/test_results_<name>.json and summary.json's `extra_tests`.
test_data: {}
# Test every stage on the test split with its best checkpoint after training.
test: true
# Also report the error of always predicting the training set's mean root-relative pose (the baseline to beat).
report_mean_pose_baseline: true
