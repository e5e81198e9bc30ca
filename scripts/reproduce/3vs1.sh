#!/usr/bin/env bash
# docs/results.md, GRF 3vs1: CoS and MAPPO on the scenario's defaults (2.5M steps, sampled and
# greedy evaluations), seed 0; the report of the greedy evaluations, as published GRF figures are.
source "$(dirname "$0")/common.sh"
cell 3vs1 cos,mappo 0
report 3vs1 results/runs/3vs1 --greedy
