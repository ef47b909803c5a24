#!/usr/bin/env bash
# Builds asolv with a GPU backend (docs/gpu.md): `scripts/build-gpu.sh cuda` or `... vulkan`.
# The result is target/gpu/asolv-<backend>, stripped, and what scripts/gpu-check.sh unpacks on a
# GPU machine that has neither cargo nor a network: the binary compressed with xz, the MuJoCo
# library it loads and the training run's videos. The compressed binary (31 MB for cuda) does not
# fit one call's carry beside the repository (64 MiB in all, the tracked tree 38.5 MiB), so it
# is split in two halves: target/gpu-carry holds the first with the rest, target/gpu-carry-2
# the second, and the check takes two calls on one warm machine (docs/gpu.md).
#
# The default build (`cargo build --release`) stays CPU-only: the GPU backends live behind the
# `cuda` and `vulkan` features and their own profile, so they never touch target/release.
set -euo pipefail
cd "$(dirname "$0")/.."
backend="${1:?usage: scripts/build-gpu.sh cuda|vulkan}"
scripts/setup-gpu-build.sh "$backend"

# The bundle folder made by setup-gpu-build.sh (tracel-llvm-bundler looks under $XDG_DATA_HOME).
export XDG_DATA_HOME="$PWD/target/gpu-llvm"
# cudarc opens libcuda at run time; at build time it needs only the CUDA version to bind to.
# 12.8's API runs on every driver from 570 on (CUDA 13 drivers included).
export CUDARC_CUDA_VERSION="${CUDARC_CUDA_VERSION:-12080}"
cargo build --profile gpu -p asolv --features "$backend"
cp target/gpu/asolv "target/gpu/asolv-$backend"

rm -rf target/gpu-carry target/gpu-carry-2
mkdir -p target/gpu-carry target/gpu-carry-2
xz -T0 -9 -c "target/gpu/asolv-$backend" > "target/gpu/asolv-$backend.xz"
split -n 2 -d -a 1 "target/gpu/asolv-$backend.xz" "target/gpu/asolv-$backend.xz.part"
mv "target/gpu/asolv-$backend.xz.part0" target/gpu-carry/
mv "target/gpu/asolv-$backend.xz.part1" target/gpu-carry-2/
(cd target/gpu && sha256sum "asolv-$backend.xz") > target/gpu-carry-2/SHA256SUMS
rm "target/gpu/asolv-$backend.xz"
mujoco="$(ldd "target/gpu/asolv-$backend" | awk '/libmujoco/ {print $3}')"
xz -T0 -9 -c "$mujoco" > "target/gpu-carry/$(basename "$mujoco").xz"

# The check's training videos, rendered here (a GPU machine may have no EGL to render with): 4
# scripted-expert episodes, seeds from 900 (far from the dataset's, evaluation's and
# train-slots' own), every 10th step as JPEG (323 frames, 0.7 MB as tar.xz).
videos="$(mktemp -d)"
trap 'rm -rf "$videos"' EXIT
"target/gpu/asolv-$backend" collect --out "$videos/dataset" --seed 900 --successes 3 --failures 1 > /dev/null
"target/gpu/asolv-$backend" replay --input "$videos/dataset" --frames "$videos/videos" --frame-every 10 --frame-format jpg > /dev/null
tar -C "$videos" -cf - videos | xz -T0 -9 > target/gpu-carry/videos.tar.xz

ls -l "target/gpu/asolv-$backend" target/gpu-carry target/gpu-carry-2
for c in target/gpu-carry target/gpu-carry-2; do
    du -cb "$c"/* | tail -1 | awk -v c="$c" '{printf "%s: %.1f MiB\n", c, $1 / 1048576}'
done
