#!/usr/bin/env bash
# docs/results.md, dcn-6: CoS, its ablation without the GCP and MAPPO at the default 2M steps
# (the LayerNorms), seeds 0-2.
source "$(dirname "$0")/common.sh"
cell dcn-6 cos,cos-no-gcp,mappo 0..3 --steps 2000000 --set run.update_threads=1
report dcn-6 results/runs/dcn-6
