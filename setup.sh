#!/usr/bin/env bash
# One-time set-up on a fresh Debian/Ubuntu machine, run as root from the repository root:
# system packages, a virtual environment with DIG and its test tools, then the main job.
set -euo pipefail
cd "$(dirname "$0")"

if ! ls /usr/lib/*/libLLVM.so.19* /usr/lib/*/libLLVM-19.so* >/dev/null 2>&1; then
  echo "== installing libllvm19 (Dr.Jit's CPU backend needs LLVM >= 16)"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "== creating .venv"
  "$PY" -m venv .venv
fi
echo "== installing dig (torch==2.13.0 is the CPU build)"
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e '.[test]'

echo "== dig doctor"
.venv/bin/dig doctor

echo "== main job: dig fit on the shipped example (examples/README.md)"
.venv/bin/dig fit --seg examples/tshirt_trousers/seg.png --camera examples/tshirt_trousers/camera.json \
    --keypoints examples/tshirt_trousers/keypoints.json --out out/tshirt_trousers --overwrite
echo "== done: open out/tshirt_trousers/report.html in a browser (or look at overlay.png, masks.png, report.json)"
