#!/usr/bin/env bash
# Installs what cos-grf needs and is missing, and nothing else:
#   1. the Debian packages the gfootball engine build needs;
#   2. the project-local venv .venv with libtorch for tch (PyPI torch, lean CPU install) and
#      numpy, gym and gfootball exactly as python_bridge/constraints.txt pins them.
# Idempotent: a stamp in .venv records what was installed; a second run checks and returns in
# well under a second. Delete .venv (or change the pins) to reinstall.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
venv="$root/.venv"
constraints="$root/python_bridge/constraints.txt"
requirements="$root/python_bridge/requirements.txt"
stamp="$venv/.cos-grf-setup"

# The tch crate (torch-sys 0.26) links libtorch 2.13.0 exactly. PyPI's wheel is a CUDA 13 build;
# libtorch_cpu.so needs only these two CUDA runtime libraries to load, so the lean install skips
# the other 3 GB. TORCH_INSTALL=full installs the whole wheel (for a GPU machine).
torch_pins=("torch==2.13.0" "nvidia-cuda-runtime==13.0.96.*" "nvidia-cuda-cupti==13.0.85.*")
torch_install=${TORCH_INSTALL:-lean}

# The engine build's packages, and the font the report's plots are labelled with.
apt_packages=(cmake build-essential pkg-config libgl1-mesa-dev libegl-dev libsdl2-dev libsdl2-image-dev
  libsdl2-ttf-dev libsdl2-gfx-dev libboost-python-dev libboost-thread-dev libboost-system-dev
  libboost-filesystem-dev fonts-dejavu-core)

say() { echo "setup: $*" >&2; }

want_stamp() {
  # Everything that, when changed, must trigger a reinstall.
  cat "$constraints" "$requirements"
  echo "torch: ${torch_pins[*]} ($torch_install)"
}

install_debian_packages() {
  local missing=() p
  for p in "${apt_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  ((${#missing[@]})) || return 0
  local sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null || { say "need root (or sudo) to install: ${missing[*]}"; exit 1; }
    sudo=sudo
  fi
  say "installing Debian packages: ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
}

find_python() {
  # pyo3 embeds the interpreter, so it must be CPython 3.11 built with a shared libpython.
  local py=${PYTHON:-python3}
  "$py" - <<'EOF' || { say "need CPython 3.11 with a shared libpython (set PYTHON=/path/to/python3.11)"; exit 1; }
import sys, sysconfig
ok = sys.version_info[:2] == (3, 11) and sysconfig.get_config_var("Py_ENABLE_SHARED") == 1
sys.exit(0 if ok else 1)
EOF
  echo "$py"
}

install_venv() {
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$(want_stamp)" ]; then
    return 0
  fi
  local py
  py=$(find_python)
  [ -x "$venv/bin/python" ] || { say "creating $venv"; "$py" -m venv "$venv"; }
  local pip=("$venv/bin/python" -m pip install --disable-pip-version-check -q -c "$constraints")
  say "installing build tools"
  "${pip[@]}" pip setuptools wheel psutil
  say "installing numpy, gym, six"
  "${pip[@]}" numpy gym six
  say "installing libtorch (torch ${torch_pins[0]#torch==}, $torch_install)"
  if [ "$torch_install" = full ]; then
    "$venv/bin/python" -m pip install --disable-pip-version-check -q "${torch_pins[0]}"
  else
    "$venv/bin/python" -m pip install --disable-pip-version-check -q --no-deps "${torch_pins[@]}"
  fi
  say "installing gfootball (builds the C++ engine the first time: about 6 minutes on 2 cores)"
  # --no-build-isolation: its build script imports psutil; an isolated build env would not have it.
  # It runs `python3` from PATH for that, so the venv must come first on PATH.
  PATH="$venv/bin:$PATH" "${pip[@]}" --no-build-isolation --no-binary gfootball -r "$requirements"
  "$venv/bin/python" -c "import gfootball.env, numpy, gym" \
    || { say "gfootball does not import in $venv; remove $venv and run 'make setup' again"; exit 1; }
  want_stamp >"$stamp"
  say "venv ready: $venv"
}

install_debian_packages
install_venv
