#!/usr/bin/env bash
# The embedded benchmark's fidelity table in one command: the pipeline (stages I-III) on both synthetic label
# conventions (annotated keypoints, and the hand model's own joints as the control) and the direct-regression
# control on the annotated labels, each for every seed; then `python -m handpose.report` pairs the runs by seed and
# writes the stage table (fidelity_<budget>.md) and the targets (fidelity_<budget>_targets.md: the gap the
# convention opens at stage I, split into the part a correction of the convention can remove and the labels' longer
# lever arm (handpose.oracle), the share stage II's refinement removes against its seed spread, stage III vs II, the
# final stage against the mean-pose baseline and against direct regression).
#
#   bash benchmarks/fidelity_table.sh                                  # budget=synthetic_gpu, seeds 42,1,2 (one GPU)
#   BUDGET=cpu_long SEEDS=42,1 bash benchmarks/fidelity_table.sh       # the same table on a CPU budget
#   bash benchmarks/fidelity_table.sh stage.generator.module.deformation_lr=1e-3   # overrides go to every run
#
# Everything lands in $OUT (default outputs/fidelity/<budget>-<time>/): pipeline/ and direct/ (Hydra multiruns, one
# folder per job) and report/. A failed job is recorded and left out of the table; the report names it.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
BUDGET=${BUDGET:-synthetic_gpu}
SEEDS=${SEEDS:-42,1,2}
OUT=${OUT:-outputs/fidelity/$BUDGET-$(date +%Y%m%d-%H%M%S)}
export WANDB_MODE=${WANDB_MODE:-offline}
# Before the first job: a GPU budget on a machine without CUDA, or a MANO run without its file, stops here once
# (instead of every job of the multiruns stopping on its own).
"$PY" -c 'import sys
from handpose.errors import ConfigError
from handpose.utils.config import check_accelerator, check_hand_model, compose_run
cfg = compose_run(sys.argv[1:])
try:
    check_hand_model(cfg)
    check_accelerator(cfg)
except ConfigError as error:
    sys.exit(f"benchmarks/fidelity_table.sh: {error}")' "budget=$BUDGET" "$@"
"$PY" -m handpose.train -m "budget=$BUDGET" "seed=$SEEDS" data.reader_options.labels=annotated,model \
  "hydra.sweep.dir=$OUT/pipeline" "$@"
"$PY" -m handpose.train -m "budget=$BUDGET" +experiment=direct_regression "seed=$SEEDS" \
  "hydra.sweep.dir=$OUT/direct" "$@"
"$PY" -m handpose.report "$OUT" --out "$OUT/report"
