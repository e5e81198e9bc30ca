#!/usr/bin/env bash
# Creates .venv-ray with Ray (scripts/setup/ray-requirements.txt), if missing: what a cluster node needs
# to run `ray start`, and what the `sweep --ray` test starts its local cluster with. cos-grf itself
# never imports it (the sweep talks to Ray's REST API).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
exec bash "$root/scripts/setup/optional-venv.sh" "$root/.venv-ray" "$root/scripts/setup/ray-requirements.txt" \
  "Ray (about 400 MB, a few minutes the first time)" ray --version
