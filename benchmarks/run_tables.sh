#!/usr/bin/env bash
# The paper's Tables 2-5 on the embedded benchmark (budget=cpu, rules=paper), as committed in docs/results/:
# Tables 2-4 with seeds 42, 1, 2 and Table 5 with seed 42. Stages shared between rows are trained once
# (reuse_stages), then two controls: stage III with the critic's loss off (λ_wass = 0, the same extra epochs without
# the critic; reuses stages I-II) and the direct-regression network under the same rules. About 100 minutes on a
# 2-core CPU. Then the tables:
#   python -m handpose.report outputs/multiruns/<time> ... --out docs/results
set -euo pipefail
PY=${PY:-python}
$PY -m handpose.train -m \
  '+experiment=table2/stages,table3/gcn,table3/gcn_critic,table3/fc,table3/fc_critic,table4/multi,table4/single,table5/all' \
  seed=42,1,2 "$@"
$PY -m handpose.train -m '+experiment=table5/pose_proj,table5/pose_proj_len,table5/pose_proj_dir' seed=42 "$@"
$PY -m handpose.train -m +experiment=table2/stages loss.lambda_wass=0.0 seed=42,1,2 "$@"
$PY -m handpose.train -m +experiment=direct_regression rules=paper seed=42,1,2 "$@"
