#!/usr/bin/env bash
# docs/results.md, ccn-4: CoS, its ablation without the GCP and MAPPO at the default 2M steps,
# seeds 0-2.
source "$(dirname "$0")/common.sh"
cell ccn-4 cos,cos-no-gcp,mappo 0..3 --set run.update_threads=1
report ccn-4 results/runs/ccn-4
