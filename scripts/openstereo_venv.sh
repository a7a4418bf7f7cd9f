#!/usr/bin/env bash
# Build a virtual environment in which OpenStereo (XiandaGuo/OpenStereo, branch v2, commit
# 23d71c92e33ad1f80dfc42bf29f5c6a914d38769) imports on the CPU beside midas-loss, for the opt-in
# tests in tests/test_openstereo_upstream.py:
#
#   scripts/openstereo_venv.sh [VENV]          # default /tmp/os-venv
#   git clone https://github.com/XiandaGuo/OpenStereo /src/OpenStereo
#   git -C /src/OpenStereo checkout 23d71c92e33ad1f80dfc42bf29f5c6a914d38769
#   MIDAS_OPENSTEREO=/src/OpenStereo VENV/bin/python -m pytest tests/test_openstereo_upstream.py
#
# OpenStereo's data transforms import torchvision. The CPU torch 2.13.0 file that CI installs has
# no matching torchvision (PyPI's fails with "operator torchvision::nms does not exist"), so this
# venv takes torch 2.14.1 with torchvision 0.29.1 (a CUDA build, about 5.6 GB, which runs on the
# CPU as well). midas-loss is installed editable from this checkout.
set -euo pipefail
VENV="${1:-/tmp/os-venv}"
HERE="$(cd "$(dirname "$0")/.." && pwd)"
PY="${PYTHON:-python3}"

if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --quiet "torch==2.14.1" "torchvision==0.29.1"
# OpenStereo's own imports (stereo.modeling, stereo.datasets, tools/train.py). timm as pinned
# by OpenStereo's requirements.txt: IGEV's feature extractor reads `act1` of a features_only
# MobileNetV2, which timm >= 0.5 no longer has (midas_loss.openstereo aliases timm.layers,
# which stereo/modeling/__init__.py imports for Fast-FoundationStereo, to timm.models.layers).
"$VENV/bin/python" -m pip install --quiet easydict tensorboard pyyaml opencv-python-headless \
    "timm==0.4.12" scikit-image thop matplotlib h5py
# midas-loss and its test tools
"$VENV/bin/python" -m pip install --quiet -e "$HERE[test]"
"$VENV/bin/python" - <<'EOF'
import torch, torchvision, easydict, timm, cv2, h5py, yaml
print(f"torch {torch.__version__}, torchvision {torchvision.__version__}, timm {timm.__version__}")
EOF
echo "venv ready: $VENV"
