# Shared by the scripts of this folder: each reruns one table of docs/results.md, cell by cell,
# into results/runs/ (a sweep skips finished runs and resumes unfinished ones, so a script that
# was stopped is completed by running it again), then reports it into results/report/TABLE/.
#   COS_GRF   the binary (default target/release/cos-grf; `make build` makes it)
#   PARALLEL  runs at a time (default 1; each run then has the machine's cores)
#   DRY_RUN=1 prints the configuration each cell would train (`cos-grf config`) and trains nothing
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
COS_GRF=${COS_GRF:-target/release/cos-grf}
PARALLEL=${PARALLEL:-1}
[ -x "$COS_GRF" ] || { echo "no $COS_GRF: run make build (or set COS_GRF)" >&2; exit 2; }

# cell SCENARIO VARIANTS SEEDS [sweep options ...]: one cell of the table, every variant and seed.
cell() {
  local scenario=$1 variants=$2 seeds=$3; shift 3
  if [ "${DRY_RUN:-0}" = 1 ]; then
    local v
    for v in ${variants//,/ }; do
      "$COS_GRF" config "$scenario" --variant "$v" "$@" > /dev/null
      echo "ok $scenario $v: $*"
    done
    return
  fi
  "$COS_GRF" sweep "$scenario" --variants "$variants" --seeds "$seeds" --parallel "$PARALLEL" --out results/runs "$@"
}

# report TABLE DIR... [report options ...]: the table's report from the run folders given.
report() {
  local table=$1; shift
  [ "${DRY_RUN:-0}" = 1 ] && { echo "ok report $table"; return; }
  "$COS_GRF" report "$@" --out "results/report/$table"
}
