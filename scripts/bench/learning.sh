#!/usr/bin/env bash
# Learning benchmark: trains VARIANTS x SEEDS on SCENARIOS with a fixed budget, P runs at a time,
# then prints the final evaluation (100 episodes) of each run and the mean +/- std over seeds.
#   scripts/bench/learning.sh [STEPS] [P]      (defaults: 1000000 steps, 2 parallel runs)
# Environment: SCENARIOS="dcn-4 dcn-6" VARIANTS="cos mappo" SEEDS="0 1 2" OUT=results/bench/learning
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
steps=${1:-1000000}
parallel=${2:-2}
scenarios=${SCENARIOS:-dcn-4 dcn-6}
variants=${VARIANTS:-cos mappo}
seeds=${SEEDS:-0 1 2}
out=${OUT:-results/bench/learning}
bin=target/release/cos-grf
mkdir -p "$out"
jobs=()
for s in $scenarios; do for v in $variants; do for seed in $seeds; do
  dir="$out/$s/$v/seed$seed"
  if [ -f "$dir/checkpoints/latest.toml" ] && grep -q "finished = true" "$dir/checkpoints/latest.toml"; then continue; fi
  if [ -f "$dir/checkpoints/latest.toml" ]; then
    jobs+=("$bin train --resume $dir --quiet")
  else
    rm -rf "$dir"
    jobs+=("$bin train $s --variant $v --seed $seed --steps $steps --eval-interval $steps --run-dir $dir --quiet")
  fi
done; done; done
start=$(date +%s)
printf '%s\n' "${jobs[@]}" | xargs -P "$parallel" -I{} sh -c '{} > /dev/null'
echo "wall: $(( $(date +%s) - start )) s for ${#jobs[@]} runs ($parallel at a time)"
printf '%-8s %-12s %-6s %10s %10s %8s %9s\n' scenario variant seed end_step return solved wall_s
for s in $scenarios; do for v in $variants; do
  for seed in $seeds; do
    dir="$out/$s/$v/seed$seed"
    eval_row=$(tail -n 1 "$dir/eval.csv"); wall=$(tail -n 1 "$dir/train.csv" | awk -F, '{print $NF}')
    echo "$eval_row" | awk -F, -v s="$s" -v v="$v" -v seed="$seed" -v w="$wall" \
      '{printf "%-8s %-12s %-6s %10.2f %10.2f %7.0f%% %9.0f\n", s, v, seed, $5, $3, 100*$7, w}'
  done
  for seed in $seeds; do tail -n 1 "$out/$s/$v/seed$seed/eval.csv"; done | awk -F, -v s="$s" -v v="$v" \
    '{n++; x+=$5; xx+=$5*$5} END {m=x/n; sd=sqrt(xx/n-m*m); printf "%-8s %-12s %-6s %10.2f +/- %.2f (mean +/- std of end steps over %d seeds)\n", s, v, "all", m, sd, n}'
done; done
