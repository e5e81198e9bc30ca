#!/usr/bin/env bash
# Creates .venv-bench with the benchmark peers (scripts/bench/requirements.txt), if missing.
# Idempotent: a stamp records what was installed.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.venv-bench"
requirements="$root/scripts/bench/requirements.txt"
stamp="$venv/.cos-grf-setup"
if [ -f "$stamp" ] && cmp -s "$stamp" "$requirements"; then
  exit 0
fi
[ -x "$venv/bin/python" ] || { echo "setup-bench: creating $venv" >&2; "${PYTHON:-python3}" -m venv "$venv"; }
echo "setup-bench: installing the benchmark peers (mpe2, vmas, torch: several GB the first time)" >&2
"$venv/bin/python" -m pip install --disable-pip-version-check -q -r "$requirements"
"$venv/bin/python" -c "import mpe2, vmas, torch"
cp "$requirements" "$stamp"
