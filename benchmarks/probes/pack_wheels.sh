#!/usr/bin/env bash
# Pack the device wheels (.whl/, from ../shared/tools/device-wheels.sh) into one xz tarball,
# .whlx/site.tar.xz, for GPU calls whose working tree would pass the 64 MiB a call may send.
# The wheels are zips of their deflated files; unzipped and re-packed with xz -9 they are about
# two thirds the size (19.6 MB -> 12.5 MB for mujoco 4.2.0, mujoco-mjx, brax and their needs,
# 2026-12-25). The tracked tree is about 46 MB, so the wheels as zips no longer fit beside it.
# Wheels that nothing imports (mujoco-studio, its wasm, websockets, pyopengl) are left out.
# The device command then starts with, in place of device-wheels.sh's pip line:
#   mkdir -p /tmp/s && tar xJf .whlx/site.tar.xz -C /tmp/s && export PYTHONPATH=/tmp/s/site:$PWD || exit;
# and the call carries [".whlx"]. An unzipped wheel is what `pip install --no-deps --target`
# writes, less console scripts, which nothing here runs.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
grep -qxF '/.whlx/' .git/info/exclude 2>/dev/null || echo '/.whlx/' >> .git/info/exclude
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
for w in .whl/*.whl; do
  case "$(basename "$w")" in mujoco_studio*|websockets*|pyopengl*) continue;; esac
  unzip -q -o "$w" -d "$tmp/site"
done
mkdir -p .whlx
tar cf - -C "$tmp" site | xz -9 -T0 > .whlx/site.tar.xz
ls -l .whlx/site.tar.xz
