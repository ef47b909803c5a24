#!/usr/bin/env bash
# Prepares this machine to build asolv's GPU backends (docs/gpu.md); scripts/build-gpu.sh calls
# it. Idempotent. Needs apt (Debian 12 or Ubuntu 24.04 packages) and root or sudo.
#
#   vulkan: nothing to build against: wgpu opens libvulkan.so.1 at run time. libvulkan1 is
#           installed so that the binary can be tried (and carried to a GPU machine without it).
#   cuda:   burn's CUDA backend compiles kernels to PTX with LLVM (cubecl-llvm), whose build
#           script would download an LLVM 23 bundle. Debian's llvm-22-dev (static, PIC, with the
#           NVPTX target; every LLVM function cubecl calls exists in 22) stands in for it: the
#           bundle's folder is made here, under target/gpu-llvm, with the file that says
#           "installed" and an llvm-config that forwards to LLVM 22's.
set -euo pipefail
cd "$(dirname "$0")/.."
backend="${1:?usage: scripts/setup-gpu-build.sh cuda|vulkan}"

# The bundle version cubecl-llvm 0.11.3's build dependency (tracel-llvm-bundler 23.1.0-4) looks for.
bundle_version="23.1.0-4"
llvm_major=22

apt_install() {
    local missing=()
    for p in "$@"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
    [ ${#missing[@]} -eq 0 ] && return
    local sudo=""
    [ "$(id -u)" -ne 0 ] && sudo="sudo"
    echo "installing ${missing[*]}"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
}

case "$backend" in
vulkan)
    apt_install libvulkan1
    ;;
cuda)
    # llvm-config lists every LLVM library, Polly's among them (packaged apart).
    apt_install "llvm-${llvm_major}-dev" "libpolly-${llvm_major}-dev" zlib1g-dev libzstd-dev
    real="/usr/lib/llvm-${llvm_major}/bin/llvm-config"
    [ -x "$real" ] || { echo "error: $real is missing after installing llvm-${llvm_major}-dev" >&2; exit 1; }
    "$real" --targets-built | grep -qw NVPTX || { echo "error: LLVM ${llvm_major} here lacks the NVPTX target" >&2; exit 1; }
    bundle="$PWD/target/gpu-llvm/tracel/tracel-llvm-${bundle_version}"
    mkdir -p "$bundle/bin"
    # --system-libs names libz3 by its full path, which the bundler passes on as a library
    # name; as -lz3 the linker finds it.
    # Written only when it changes: cubecl-llvm's build script watches these files, and a new
    # modification time alone rebuilds the whole GPU stack (15 minutes on 2 cores).
    wrapper="$(mktemp)"
    cat > "$wrapper" <<EOF
#!/bin/sh
# Made by scripts/setup-gpu-build.sh: LLVM ${llvm_major} in place of tracel's LLVM ${bundle_version} bundle.
"$real" "\$@" | sed -e 's#[^ ]*/libz3\.so[^ ]*#-lz3#g'
EOF
    if cmp -s "$wrapper" "$bundle/bin/llvm-config"; then
        rm "$wrapper"
    else
        chmod +x "$wrapper"
        mv "$wrapper" "$bundle/bin/llvm-config"
    fi
    [ -e "$bundle/.tracel-llvm-installed" ] || touch "$bundle/.tracel-llvm-installed"
    echo "LLVM $("$real" --version) stands in for the bundle at $bundle"
    ;;
*)
    echo "error: unknown backend '$backend': cuda or vulkan" >&2
    exit 2
    ;;
esac
