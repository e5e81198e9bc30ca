#!/bin/bash
# The four CN cells at their default budgets, CoS with vq_preset=grouped against MAPPO, seeds 0-2
# (issue 46). Resumes: each sweep skips finished runs and continues unfinished ones.
set -u
B=${BIN:?set BIN to a copy of the cos-grf binary}
cd "$(dirname "$0")"
mkdir -p logs
for cell in dcn-4 ccn-4 dcn-6 ccn-6; do
  for v in cos mappo; do
    extra=""; [ $v = cos ] && extra="--set vq_preset=grouped"
    "$B" sweep $cell --variants $v --seeds 0..3 --parallel 1 --set update_threads=1 $extra --out runs >> logs/$cell-$v.log 2>&1
  done
done
