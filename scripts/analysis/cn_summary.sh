#!/usr/bin/env bash
# One CN study committed under results/NAME (NAME = cn/SCENARIO/STUDY, or cn/all/STUDY): the
# report of the run folders under DIRS (runs stopped early count, at their last evaluation): the
# end-step tables with CoS against MAPPO, the curves, and the seed-0 CoS group pictures.
#   scripts/analysis/cn_summary.sh NAME DIR [DIR ...]
#   e.g. scripts/analysis/cn_summary.sh cn/dcn-6/layer-norm-2m results/runs/dcn-6
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
name=$1; shift
bin=target/release/cos-grf
out=results/$name
tmp=$(mktemp -d)
"$bin" report "$@" --out "$tmp" --include-unfinished >/dev/null
rm -rf "$out"
mkdir -p "$out"
cp "$tmp"/end_steps.md "$tmp"/end_steps.csv "$tmp"/curves_*.png "$out/"
if [ -f "$tmp/comparison.csv" ]; then cp "$tmp/comparison.csv" "$out/"; fi
for picture in "$tmp"/groups/*_cos_seed0_*.png; do
  if [ -e "$picture" ]; then mkdir -p "$out/groups" && cp "$picture" "$out/groups/"; fi
done
rm -rf "$tmp"
find "$out" -type f | sort
