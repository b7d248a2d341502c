#!/usr/bin/env bash
# Creates .venv and installs the pinned dependencies; apt for system libraries where missing.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
PYTHON=${PYTHON:-$(command -v python3.11 || command -v python3)}

as_root() {
  if [ "$(id -u)" -eq 0 ]; then "$@"; elif command -v sudo >/dev/null; then sudo "$@"; else
    echo "need root to run: $*" >&2; return 1; fi
}

# open3d needs libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo '>> installing libusb-1.0-0 (needed by open3d)'
  as_root apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || {
    as_root apt-get update -q >/dev/null && as_root apt-get install -y -q libusb-1.0-0 >/dev/null; }
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo ">> creating $VENV with $PYTHON"
  "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip 2>&1 | grep -v '^WARNING: Location' || true
echo '>> installing pinned dependencies (requirements.txt)'
"$VENV/bin/python" -m pip install -q -r requirements.txt 2>&1 | grep -v '^WARNING: Location' || true
"$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e . 2>&1 \
  | grep -v '^WARNING: Location' || true
"$VENV/bin/python" -c 'import torch, open3d, CSF, faiss, rclpy, rosbags, map_closures
from forestlpr_ros.model.timm_compat import import_timm; import_timm()' \
  || { echo 'dependency check failed' >&2; exit 1; }
# Compile the numba kernels (verification, preprocessing, BEV) once into their cache (tens
# of seconds on a 2-core machine), so the first node, test or demo only loads them.
echo '>> compiling the numba kernels'
"$VENV/bin/python" -c 'from forestlpr_ros.loop_closure import voxels; voxels.warm_up()
from forestlpr_ros.preprocessing import denoise, ground, height
denoise.warm_up(); ground.warm_up(); height.warm_up()
from forestlpr_ros.bev import density; density.warm_up()' \
  || { echo 'numba kernel compilation failed' >&2; exit 1; }
touch "$VENV/.installed"
