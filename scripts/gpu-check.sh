#!/usr/bin/env bash
# The GPU check (docs/gpu.md): two calls on one warm machine with an NVIDIA GPU and no cargo or
# network, the second at most 10 minutes. It needs what `scripts/build-gpu.sh cuda` (or vulkan)
# left in target/gpu-carry and target/gpu-carry-2 (the compressed binary in two halves,
# libmujoco and the training videos), and the repository's files (the reference fixtures and the
# embedded default's weights). The two halves can't travel in one call (64 MiB with the
# repository), so:
#
#   scripts/gpu-check.sh probe          (carry target/gpu-carry: it stays on the machine)
#   scripts/gpu-check.sh [cuda|vulkan]  (carry target/gpu-carry-2, right after, same machine)
#
# Every step runs even when one before it failed; each writes its output under $OUT (default
# target/gpu-check), and the summary at the end says which failed.
#   1. the machine: GPU, driver, Vulkan ICDs, the libraries the backends open;
#   2. conformance: the reference fixtures on the GPU (f32 bound: each fixture's, 1e-4 or tighter);
#   3. asolv bench on the GPU beside PyTorch on the same GPU (strict f32, no TF32): ViT-B/14 at
#      336x504, batch 1, 16 and 64, the embedded default, SOLV's training step at batch 48;
#   4. short train-slots runs on the carried videos (4 scripted episodes, 323 frames): the
#      sim-default recipe on the embedded backbone, and SOLV's recipe (--preset solv) on random
#      ViT-B/14 weights, on the GPU;
#   5. meanwhile, on 2 CPU cores (the GPU side on the others): the same sim-default run and
#      SOLV's training step (bench's row).
# Each step is cut at a limit of its own (570 s in all), so one that hangs doesn't cost the rest.
set -uo pipefail
cd "$(dirname "$0")/.."
backend="${1:-cuda}"
out="${OUT:-target/gpu-check}"
mkdir -p "$out"
rm -f "$out/failed.txt"
# step NAME SECONDS COMMAND...: one step, its output under $out, cut at SECONDS so that a hang
# leaves time for the steps after it; a failure is noted in $out/failed.txt.
step() {
    local name="$1" limit="$2"
    shift 2
    echo "== $name: $*"
    local start=$SECONDS
    # Through bash, so that COMMAND may be one of the functions below (exported).
    timeout --kill-after=10 "$limit" bash -c '"$@"' "$name" "$@" > "$out/$name.out" 2> "$out/$name.err"
    local rc=$?
    tail -n 25 "$out/$name.out"
    tail -n 8 "$out/$name.err"
    echo "== $name: rc=$rc, $((SECONDS - start)) s"
    [ $rc -eq 0 ] || echo "$name (rc $rc)" >> "$out/failed.txt"
}

probe() {
    nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv
    ls /usr/share/vulkan/icd.d /etc/vulkan/icd.d /usr/local/nvidia/share/vulkan/icd.d 2>&1
    ldconfig -p | grep -E 'libcuda\.|libGLX_nvidia|libvulkan|libEGL' || true
    command -v nvcc && nvcc --version | tail -n 2
    nproc
}
export -f probe
step probe 30 probe
if [ "$backend" = probe ]; then
    ls -l target/gpu-carry
    [ -f target/gpu-carry/asolv-*.xz.part0 ] || { echo "error: target/gpu-carry did not travel: carry it" >&2; exit 1; }
    echo "== the first half is here; now the second call: scripts/gpu-check.sh cuda, carrying target/gpu-carry-2"
    exit 0
fi

# The carried binary (its two halves joined and checked) and MuJoCo, unpacked outside the
# repository.
bin=/tmp/asolv-gpu
mkdir -p "$bin"
packed="$bin/asolv-$backend.xz"
cat "target/gpu-carry/asolv-$backend.xz.part0" "target/gpu-carry-2/asolv-$backend.xz.part1" > "$packed" 2> /dev/null
if ! (sums="$PWD/target/gpu-carry-2/SHA256SUMS" && cd "$bin" && sha256sum --quiet -c "$sums"); then
    echo "error: the binary's halves are missing or don't match: the first call (scripts/gpu-check.sh probe," >&2
    echo "carrying target/gpu-carry) must run on this same machine just before this one (carrying target/gpu-carry-2)" >&2
    exit 1
fi
xz -dc "$packed" > "$bin/asolv-$backend"
for f in target/gpu-carry/*.xz; do
    case "$f" in
        *.tar.xz) tar -C "$bin" -xJf "$f" ;;
        *) xz -dc "$f" > "$bin/$(basename "${f%.xz}")" ;;
    esac
done
chmod +x "$bin/asolv-$backend"
export LD_LIBRARY_PATH="$bin${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
ldd "$bin/asolv-$backend" | grep -E 'not found|libmujoco|libstdc|libzstd'
# The CUDA backend reads libdevice from $CUDA_PATH/nvvm/libdevice (the toolkit's; the PyPI wheel
# nvidia-cuda-nvcc has it too).
if [ -z "${CUDA_PATH:-}" ] && command -v nvcc > /dev/null; then
    CUDA_PATH="$(dirname "$(dirname "$(readlink -f "$(command -v nvcc)")")")"
    export CUDA_PATH
fi
echo "CUDA_PATH=${CUDA_PATH:-unset}"
asolv="$bin/asolv-$backend"

# The GPU side runs on all cores but the 2 first; the CPU side meanwhile on those 2 (as the CPU
# figures elsewhere).
cores="$(nproc)"
gpu_cores="$([ "$cores" -ge 4 ] && echo "2-$((cores - 1))" || echo "0-$((cores - 1))")"
on_gpu_cores() { taskset -c "$gpu_cores" "$@"; }
# The same short training run on each side, same seed; the steps/s come from each run's report.
train() {
    local device="$1"
    shift
    rm -rf "/tmp/train-slots-$device"
    "$@" "$asolv" --device "$device" train-slots --preset sim-default --backbone-weights crates/asolv-encoders/default/backbone.safetensors \
        --videos "$bin/videos" --epochs 1 --steps-per-epoch 30 --checkpoint-every 30 --out "/tmp/train-slots-$device" --json
}
# SOLV's own recipe (--preset solv: ViT-B/14 at 336x504, batch 48) through train-slots on the
# GPU, on random ViT-B/14 weights written here (the official file can't travel); 10 steps.
solv() {
    rm -rf /tmp/train-slots-solv
    python3 scripts/random_dinov2_weights.py /tmp/vitb14_random.safetensors &&
        on_gpu_cores "$asolv" --device "$backend" train-slots --preset solv --backbone-weights /tmp/vitb14_random.safetensors \
            --videos "$bin/videos" --epochs 1 --steps-per-epoch 10 --checkpoint-every 10 --out /tmp/train-slots-solv --json
}
export -f train solv on_gpu_cores
export asolv bin backend gpu_cores

# The CPU side: the sim-default run, and SOLV's training step (bench's row, batch 16 on the CPU)
# for the ratio per window against the GPU's batch-48 row.
(
    step train-slots-cpu 150 train cpu taskset -c 0,1
    step train-step-cpu 200 taskset -c 0,1 "$asolv" --device cpu bench --only train-step --warmup 1 --runs 2 --no-pytorch --json
) > "$out/cpu-side.log" 2>&1 &
cpu_side=$!

step conformance 60 on_gpu_cores "$asolv" --device "$backend" conformance --json
step bench 270 on_gpu_cores "$asolv" --device "$backend" bench --warmup 2 --runs 5 --peak-gflops 66900 --pytorch-script scripts/bench_pytorch.py --json
step train-slots-gpu 90 train "$backend" taskset -c "$gpu_cores"
step train-slots-solv-gpu 150 solv

wait "$cpu_side"
cat "$out/cpu-side.log"
failed="$(cat "$out/failed.txt" 2> /dev/null | paste -sd, -)"
echo "== summary: failed: ${failed:-none}; outputs in $out"
[ -z "$failed" ]
