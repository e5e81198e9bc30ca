#!/bin/bash
# Trains every variant briefly with two builds of cos-grf on one update thread and compares what
# they wrote: train.csv's columns (all but the timings) and eval.csv, to the bit. For changes
# that must not change what is computed (refactors).
#   scripts/dev/same-as-build.sh OLD_BINARY NEW_BINARY OUT_DIR [VARIANT ...]
# A column one build writes and the other does not is listed, not failed: a change may add or
# drop the columns of the families that never fill them.
set -euo pipefail
old=$1 new=$2 out=$3; shift 3
variants=${*:-cos mappo cos-no-gcp cos-no-ggp vdn qmix roma rode maddpg matd3}
common=(--steps 24000 --set eval_interval=12000 --set eval_episodes=20 --set update_threads=1
        --set jump=0.2 --set ddpg_warmup_steps=2000 --set rode_pretrain_steps=6000 --quiet)
mkdir -p "$out"
status=0
for v in $variants; do
  case $v in maddpg|matd3) scenario=ccn-4 ;; *) scenario=dcn-4 ;; esac
  for side in old new; do
    bin=$old; [ $side = new ] && bin=$new
    rm -rf "$out/$side/$v"
    "$bin" train $scenario --variant $v --seed 3 --run-dir "$out/$side/$v" "${common[@]}" > "$out/$side-$v.log" 2>&1
  done
  python3 - "$out/old/$v" "$out/new/$v" "$v" <<'PY' || status=1
import csv, sys
old, new, variant = sys.argv[1:4]
timing = {"steps_per_s", "collect_s", "env_s", "update_s", "vq_update_s", "wall_s"}
def table(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return rows
bad = []
for name in ["train.csv", "eval.csv"]:
    a, b = table(f"{old}/{name}"), table(f"{new}/{name}")
    if len(a) != len(b):
        bad.append(f"{name}: {len(a)} rows against {len(b)}")
        continue
    ka, kb = set(a[0]), set(b[0])
    only = sorted(ka ^ kb)
    if only:
        print(f"{variant} {name}: columns in one build only: {' '.join(only)}")
    for col in sorted((ka & kb) - timing):
        diff = [i for i, (x, y) in enumerate(zip(a, b)) if x[col] != y[col]]
        if diff:
            bad.append(f"{name} column {col} differs from row {diff[0]} ({a[diff[0]][col]} against {b[diff[0]][col]})")
print(f"{variant}: " + ("same to the bit" if not bad else "DIFFERENT\n  " + "\n  ".join(bad)))
sys.exit(1 if bad else 0)
PY
done
exit $status
