#!/usr/bin/env bash
# The CN learning summary committed under results/summaries/cn-learning/: the grid's report
# (end-step tables with CoS against MAPPO, curves), one group picture per scenario, and the report
# of each study (observation, network and reward variants; runs stopped early count).
#   scripts/bench/cn_summary.sh GRID_RUNS [STUDY_RUNS ...]
#   e.g. scripts/bench/cn_summary.sh results/grid/runs results/study/*/runs
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
grid=$1; shift
bin=target/release/cos-grf
out=results/summaries/cn-learning
tmp=$(mktemp -d)
"$bin" report "$grid" --out "$tmp/grid" --include-unfinished >/dev/null
mkdir -p "$out/groups"
cp "$tmp/grid"/end_steps.md "$tmp/grid"/end_steps.csv "$tmp/grid"/curves_*.png "$out/"
if [ -f "$tmp/grid/comparison.csv" ]; then cp "$tmp/grid/comparison.csv" "$out/"; fi
for picture in "$tmp/grid"/groups/*_cos_seed0_*.png; do cp "$picture" "$out/groups/"; done
for runs in "$@"; do
  name=$(basename "$(dirname "$runs")")
  "$bin" report "$runs" --out "$tmp/$name" --include-unfinished >/dev/null
  mkdir -p "$out/study/$name"
  cp "$tmp/$name"/end_steps.md "$tmp/$name"/curves_*_end_step.png "$out/study/$name/"
done
rm -rf "$tmp"
find "$out" -type f | sort
