#!/usr/bin/env bash
# docs/results.md, ccn-6: CoS and MAPPO at 2M steps with the LayerNorms, seeds 0-2.
source "$(dirname "$0")/common.sh"
cell ccn-6 cos,mappo 0..3 --steps 2000000 --set ppo.layer_norm=true --set run.update_threads=1
report ccn-6 results/runs/ccn-6
