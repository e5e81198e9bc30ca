#!/usr/bin/env bash
# The CN learning summary committed under results/summaries/cn-learning/: the grid's report
# (end-step table with CoS against MAPPO, curves), one group picture per scenario, and the
# observation study's report.
#   scripts/bench/cn_summary.sh GRID_RUNS STUDY_RUNS...   (e.g. results/grid/runs results/study/*/runs)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
grid=$1; shift
bin=target/release/cos-grf
out=results/summaries/cn-learning
tmp=$(mktemp -d)
"$bin" report "$grid" --out "$tmp/grid"
mkdir -p "$out/groups"
cp "$tmp/grid"/end_steps.md "$tmp/grid"/end_steps.csv "$tmp/grid"/curves_*.png "$out/"
[ -f "$tmp/grid/comparison.csv" ] && cp "$tmp/grid/comparison.csv" "$out/"
for picture in "$tmp/grid"/groups/*_cos_seed0_*.png; do cp "$picture" "$out/groups/"; done
if [ $# -gt 0 ]; then
  "$bin" report "$@" --out "$tmp/study"
  mkdir -p "$out/study"
  cp "$tmp/study"/end_steps.md "$tmp/study"/end_steps.csv "$tmp/study"/curves_*.png "$out/study/"
fi
rm -rf "$tmp"
ls -R "$out"
