#!/usr/bin/env python3
"""Makes tests/fixtures/reference/ from the full reference set (../shared/fixtures): the
files that the plain-clone tests read, each input and output cut to its first sample.

The reference fixtures are the original implementations' outputs on random weights (see
their README); every component they check computes each sample of a batch on its own (a
ViT, a spatial binder, clustering per sample), so the first sample's outputs are exactly the
originals' outputs for the first sample's inputs. Weights are kept whole. SOLV's training
forward needs its 23 MB checkpoint and is left to the full set (ASOLV_FIXTURES).

Plain Python, no packages: a safetensors file is an 8-byte header length, a JSON header and
row-major tensors, so the first sample of a tensor is the first 1/B of its bytes.

    python3 scripts/subset_reference_fixtures.py ../shared/fixtures tests/fixtures/reference
"""
import json
import shutil
import struct
import sys
from pathlib import Path

# File -> what is cut (tensors whose names start with these prefixes lose all but sample 0).
SUBSET = {
    "dinov2_tiny.safetensors": ("input.", "output."),
    "asolv_head.safetensors": ("input.", "output."),
}
COPIED = ["dinov2_tiny.pth"]


def first_sample(src: Path, dst: Path, prefixes) -> None:
    raw = src.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    data = raw[8 + n :]
    meta = header.pop("__metadata__", {})
    meta["subset"] = json.dumps(f"first sample of every input and output of {src.name}")
    out_header, chunks, offset = {"__metadata__": meta}, [], 0
    for name, t in sorted(header.items(), key=lambda kv: kv[1]["data_offsets"][0]):
        begin, end = t["data_offsets"]
        shape = list(t["shape"])
        if name.startswith(prefixes) and shape and shape[0] > 1:
            end = begin + (end - begin) // shape[0]
            shape[0] = 1
        chunks.append(data[begin:end])
        out_header[name] = {"dtype": t["dtype"], "shape": shape, "data_offsets": [offset, offset + end - begin]}
        offset += end - begin
    text = json.dumps(out_header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    dst.write_bytes(struct.pack("<Q", len(text)) + text + b"".join(chunks))


def main() -> None:
    src, dst = Path(sys.argv[1]), Path(sys.argv[2])
    dst.mkdir(parents=True, exist_ok=True)
    for name, prefixes in SUBSET.items():
        first_sample(src / name, dst / name, prefixes)
    for name in COPIED:
        shutil.copyfile(src / name, dst / name)
    for p in sorted(dst.iterdir()):
        print(f"{p}: {p.stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
