#!/usr/bin/env bash
# Fetches the py3.12 x86-64 wheels that benchmarks/gpu_check.sh's preprocessing and clustering parts need on the
# GPU machine (which has no network and lacks these), into .whl/ (git-ignored). Carry .whl with the command and
# install them there first:
#   python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl/*.whl
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
platforms=()
for n in 17 24 27 28 31 34 35; do platforms+=(--platform "manylinux_2_${n}_x86_64"); done
platforms+=(--platform manylinux2014_x86_64 --platform manylinux1_x86_64 --platform any)
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp "${platforms[@]}" \
    -d .whl open_clip_torch==2.32.0 ftfy==6.3.1 wcwidth regex segment-anything==1.0 hdbscan==0.8.44 plyfile==1.1.3
ls .whl
