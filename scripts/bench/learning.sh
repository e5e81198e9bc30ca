#!/usr/bin/env bash
# Learning benchmark: a sweep of VARIANTS x SEEDS on each of SCENARIOS with a fixed budget, P runs
# at a time (finished runs are skipped, unfinished ones resumed), then the report: the end-step
# table with CoS against MAPPO (OUT/report/end_steps.md), learning curves and group pictures.
#   scripts/bench/learning.sh [STEPS] [P]      (defaults: 1000000 steps, 2 parallel runs)
# Environment: SCENARIOS="dcn-4 dcn-6" VARIANTS="cos,mappo" SEEDS="0..3" OUT=results/bench/learning
#   EVAL=STEPS/4 (steps between evaluations), SET="key=value ..." (training options for every run)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
steps=${1:-1000000}
parallel=${2:-2}
out=${OUT:-results/bench/learning}
eval_every=${EVAL:-$((steps / 4))}
bin=target/release/cos-grf
sets=(--set "eval_interval=$eval_every")
for assignment in ${SET:-}; do sets+=(--set "$assignment"); done
for scenario in ${SCENARIOS:-dcn-4 dcn-6}; do
  "$bin" sweep "$scenario" --variants "${VARIANTS:-cos,mappo}" --seeds "${SEEDS:-0..3}" --steps "$steps" \
    --parallel "$parallel" "${sets[@]}" --out "$out/runs"
done
"$bin" report "$out/runs" --out "$out/report"
cat "$out/report/end_steps.md"
