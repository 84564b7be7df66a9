#!/usr/bin/env bash
# Create (or update) the virtual environment .venv with everything CrossMaps needs off-board:
# torch, open_clip, the offline MiniLM text model, Zenoh, FastAPI, rosbags and the test tools.
# A rover needs only `pip install .[bridge]` (no torch).
#
# torch is pinned to the release this project is tested with; pip takes it from a local wheel
# cache where one exists. Re-running is cheap: pip skips what is already installed.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${CROSSMAPS_VENV:-.venv}"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
"$venv/bin/python" -m pip install -q --upgrade pip
"$venv/bin/python" -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
"$venv/bin/python" -m pip install -q -e ".[server,bridge,test]"
echo "CrossMaps installed in $venv"
