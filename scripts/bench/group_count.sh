#!/usr/bin/env bash
# The group-count study: CoS on dcn-10 with K codebook entries (groups) in KS, SEEDS each, then the
# final return against K (OUT/report/vs_codebook_size_dcn-10.png). The paper finds 5 groups best
# for 10 agents.
#   scripts/bench/group_count.sh [STEPS] [P]   (defaults: 300000 steps, 2 parallel runs)
# Environment: KS="1 2 5 10" SEEDS="0..2" OUT=results/bench/group_count
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
steps=${1:-300000}
parallel=${2:-2}
out=${OUT:-results/bench/group_count}
bin=target/release/cos-grf
for k in ${KS:-1 2 5 10}; do
  # One root per K: the run folders of a sweep are named by variant and seed only.
  "$bin" sweep dcn-10 --variants cos --seeds "${SEEDS:-0..2}" --steps "$steps" --parallel "$parallel" \
    --set "codebook_size=$k" --set "eval_interval=$((steps / 4))" --out "$out/runs/K$k"
done
"$bin" report "$out/runs" --vs codebook_size --out "$out/report"
cat "$out/report/end_steps.md"
