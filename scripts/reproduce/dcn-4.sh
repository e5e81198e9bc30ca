#!/usr/bin/env bash
# docs/results.md, dcn-4: CoS and MAPPO at 1M steps on the defaults (the LayerNorms), seeds 0-2.
source "$(dirname "$0")/common.sh"
cell dcn-4 cos,mappo 0..3 --steps 1000000 --set eval_interval=250000 --set run.update_threads=1
report dcn-4 results/runs/dcn-4
