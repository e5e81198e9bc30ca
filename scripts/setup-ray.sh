#!/usr/bin/env bash
# Creates .venv-ray with Ray (scripts/ray-requirements.txt), if missing: what a cluster node needs
# to run `ray start`, and what the `sweep --ray` test starts its local cluster with. cos-grf itself
# never imports it (the sweep talks to Ray's REST API). Idempotent: a stamp records what was
# installed.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.venv-ray"
requirements="$root/scripts/ray-requirements.txt"
stamp="$venv/.cos-grf-setup"
if [ -f "$stamp" ] && cmp -s "$stamp" "$requirements"; then
  exit 0
fi
[ -x "$venv/bin/python" ] || { echo "setup-ray: creating $venv" >&2; "${PYTHON:-python3}" -m venv "$venv"; }
echo "setup-ray: installing Ray (about 400 MB, a few minutes the first time)" >&2
"$venv/bin/python" -m pip install --disable-pip-version-check -q -r "$requirements"
"$venv/bin/ray" --version >/dev/null
cp "$requirements" "$stamp"
