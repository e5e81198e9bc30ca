#!/usr/bin/env bash
# docs/results.md, dcn-10 and ccn-10: CoS and MAPPO at 1M steps, seeds 0-2.
source "$(dirname "$0")/common.sh"
cell dcn-10 cos,mappo 0..3 --steps 1000000 --set run.update_threads=1
cell ccn-10 cos,mappo 0..3 --steps 1000000 --set run.update_threads=1
report cn-10 results/runs/dcn-10 results/runs/ccn-10
