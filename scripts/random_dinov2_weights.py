#!/usr/bin/env python3
"""Random weights under DINOv2's official parameter names, as a safetensors file.

For timing SOLV's recipe (`asolv train-slots --preset solv --backbone-weights FILE`) where the
official ViT-B/14 file (346 MB) can be neither downloaded nor carried: scripts/gpu-check.sh
writes one on the GPU machine. The values are of no use beyond timing. Python's standard library
only (the GPU machine's Python may have no NumPy).

    scripts/random_dinov2_weights.py OUT.safetensors [--embed-dim 768 --depth 12 --patch 14 --pos-grid 37]

Every value is +-[2^-8, 2^-7) with a random sign and mantissa: small enough that a 12-block
forward stays finite, drawn from os.urandom and shaped bytewise (no per-value Python loop).
"""
import argparse
import json
import os
import struct


def shapes(d, depth, patch, grid):
    """DINOv2's parameters (torch hub `dinov2_vit*14` names) and their shapes."""
    yield "cls_token", [1, 1, d]
    yield "pos_embed", [1, 1 + grid * grid, d]
    yield "mask_token", [1, d]
    yield "patch_embed.proj.weight", [d, 3, patch, patch]
    yield "patch_embed.proj.bias", [d]
    for i in range(depth):
        b = f"blocks.{i}."
        yield b + "norm1.weight", [d]
        yield b + "norm1.bias", [d]
        yield b + "attn.qkv.weight", [3 * d, d]
        yield b + "attn.qkv.bias", [3 * d]
        yield b + "attn.proj.weight", [d, d]
        yield b + "attn.proj.bias", [d]
        yield b + "ls1.gamma", [d]
        yield b + "norm2.weight", [d]
        yield b + "norm2.bias", [d]
        yield b + "mlp.fc1.weight", [4 * d, d]
        yield b + "mlp.fc1.bias", [4 * d]
        yield b + "mlp.fc2.weight", [d, 4 * d]
        yield b + "mlp.fc2.bias", [d]
        yield b + "ls2.gamma", [d]
    yield "norm.weight", [d]
    yield "norm.bias", [d]


def small_random_f32(count):
    """`count` little-endian float32s of magnitude [2^-8, 2^-7), random sign and mantissa."""
    data = bytearray(os.urandom(4 * count))
    # Byte 3: sign bit kept, then the exponent's top 7 bits of 119 (2^-8); byte 2: the
    # exponent's last bit (1), then 7 mantissa bits kept.
    data[3::4] = data[3::4].translate(bytes((x & 0x80) | 0x3B for x in range(256)))
    data[2::4] = data[2::4].translate(bytes(x | 0x80 for x in range(256)))
    return data


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("out")
    p.add_argument("--embed-dim", type=int, default=768)
    p.add_argument("--depth", type=int, default=12)
    p.add_argument("--patch", type=int, default=14)
    p.add_argument("--pos-grid", type=int, default=37)
    a = p.parse_args()
    header, offset = {}, 0
    tensors = list(shapes(a.embed_dim, a.depth, a.patch, a.pos_grid))
    for name, shape in tensors:
        size = 4
        for s in shape:
            size *= s
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [offset, offset + size]}
        offset += size
    header["__metadata__"] = {"made_by": "scripts/random_dinov2_weights.py (random, for timing only)"}
    encoded = json.dumps(header).encode()
    encoded += b" " * (-len(encoded) % 8)
    with open(a.out + ".tmp", "wb") as f:
        f.write(struct.pack("<Q", len(encoded)))
        f.write(encoded)
        for name, _ in tensors:
            start, end = header[name]["data_offsets"]
            f.write(small_random_f32((end - start) // 4))
    os.replace(a.out + ".tmp", a.out)
    print(f"{a.out}: {len(tensors)} tensors, {offset / 2**20:.0f} MiB")


if __name__ == "__main__":
    main()
