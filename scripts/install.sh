#!/usr/bin/env bash
# Installs ilov3splat-ns into the current Python environment, with the system library open3d needs.
#   bash scripts/install.sh          the package (editable)
#   bash scripts/install.sh test     the package and the test requirements
# Keeps an already-installed torch/torchvision (pinned in the same pip call, so resolving nerfstudio cannot swap
# them); otherwise installs torch 2.14.1 + torchvision 0.29.1, the pair known to work together on CPU and CUDA.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
extra="${1:-}"
python="${PYTHON:-python3}"

# open3d (nerfstudio reads point clouds with it) needs libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "install.sh: libusb-1.0 is missing; install it (Debian/Ubuntu: sudo apt-get install libusb-1.0-0)" >&2
        exit 1
    fi
fi

torch_pins=$("$python" - <<'PY' 2>/dev/null || true
import torch, torchvision
# without the local tag (+cu130): the public version matches the installed build
print(f"torch=={torch.__version__.split('+')[0]} torchvision=={torchvision.__version__.split('+')[0]}")
PY
)
[ -n "$torch_pins" ] || torch_pins="torch==2.14.1 torchvision==0.29.1"
target="."
[ "$extra" = test ] && target=".[test]"

# The viewer's browser test drives Debian's Chromium with selenium (tests/test_viewer.py); without root or apt it
# skips with the reason, so this is best effort.
if [ "$extra" = test ] && ! command -v chromedriver >/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        { apt-get update -qq && apt-get install -y -qq chromium chromium-driver >/dev/null; } || echo "install.sh: chromium not installed" >&2
    else
        echo "install.sh: no root/apt for chromium + chromium-driver; the browser test will skip" >&2
    fi
fi
# shellcheck disable=SC2086
"$python" -m pip install -q $torch_pins -e "$target"
echo "install.sh: installed ilov3splat-ns with $torch_pins"
