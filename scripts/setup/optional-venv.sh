#!/usr/bin/env bash
# Creates one of the project's optional venvs (the benchmark peers, Ray) with the packages of a
# requirements file, if missing, then checks it. Idempotent: a stamp in the venv records what was
# installed; a second run returns at once.
# Usage: optional-venv.sh VENV REQUIREMENTS "what is installed" CHECK-COMMAND [ARGS...]
#   (CHECK-COMMAND is looked up in the venv's bin/.)
set -euo pipefail
venv=$1 requirements=$2 what=$3
shift 3
stamp="$venv/.cos-grf-setup"
if [ -f "$stamp" ] && cmp -s "$stamp" "$requirements"; then
  exit 0
fi
[ -x "$venv/bin/python" ] || { echo "setup: creating $venv" >&2; "${PYTHON:-python3}" -m venv "$venv"; }
echo "setup: installing $what into $venv" >&2
"$venv/bin/python" -m pip install --disable-pip-version-check -q -r "$requirements"
check=$1
shift
"$venv/bin/$check" "$@" >/dev/null
cp "$requirements" "$stamp"
