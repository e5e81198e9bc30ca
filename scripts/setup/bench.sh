#!/usr/bin/env bash
# Creates .venv-bench with the benchmark peers (scripts/bench/requirements.txt), if missing.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
exec bash "$root/scripts/setup/optional-venv.sh" "$root/.venv-bench" "$root/scripts/bench/requirements.txt" \
  "the benchmark peers (mpe2, vmas, torch: several GB the first time)" python -c "import mpe2, vmas, torch"
