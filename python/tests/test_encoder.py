"""asolv.Encoder against the CLI's `asolv encode`, and its errors."""

import struct
import subprocess
import threading
import time
import zlib

import numpy as np
import pytest

import asolv


def write_png(path, frame):
    """An 8-bit RGB PNG of an (H, W, 3) uint8 array, lossless (no image library needed)."""
    h, w, _ = frame.shape
    rows = b"".join(b"\x00" + frame[y].tobytes() for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def frames(n, h=240, w=320, seed=0):
    """Frames with structure at every scale: smooth colour gradients, blocks and noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        base = np.stack([x * 255 // w, y * 255 // h, ((x // 40 + y // 40 + i) % 2) * 200], axis=-1)
        out[i] = np.clip(base + rng.integers(-20, 21, size=(h, w, 3)), 0, 255)
    return out


@pytest.fixture(scope="module")
def encoder():
    return asolv.Encoder()


def test_the_default_encoder_gives_k_slots_of_what_and_where(encoder):
    assert encoder.dim == 4 * (128 + 100)
    assert encoder.name == "asolv-k4"
    assert encoder.config["head"]["k"] == 4
    assert "embedded_default" in encoder.weights
    out = encoder.encode(frames(2))
    assert out.shape == (2, 912) and out.dtype == np.float32
    assert np.isfinite(out).all()
    assert asolv.Encoder(what_only=True).dim == 4 * 128


def test_encode_equals_the_cli_bit_for_bit(encoder, cli, tmp_path):
    batch = frames(10, seed=1)
    for i, frame in enumerate(batch):
        write_png(tmp_path / f"frame_{i:02d}.png", frame)
    out = tmp_path / "cli.npy"
    subprocess.run([cli, "encode", str(tmp_path), "--out", str(out)], check=True, capture_output=True)
    # 10 frames: the CLI's batches of 8 and 2, as Encoder's default batch makes them.
    assert np.array_equal(np.load(out), encoder.encode(batch))


def test_bf16_products_equal_the_cli_s_bit_for_bit_and_stay_near_f32(cli, tmp_path):
    batch = frames(3, seed=4)
    for i, frame in enumerate(batch):
        write_png(tmp_path / f"frame_{i:02d}.png", frame)
    out = tmp_path / "cli.npy"
    subprocess.run([cli, "--matmul", "bf16", "encode", str(tmp_path), "--out", str(out), "--baseline", "byol"], check=True, capture_output=True)
    with pytest.warns(UserWarning):
        encoder = asolv.Encoder.baseline("byol")
    assert asolv.matmul() == "f32 (FMA)"
    exact = encoder.encode(batch)
    try:
        assert asolv.set_matmul("bf16").startswith("bf16 (")
        reduced = encoder.encode(batch)
    finally:
        assert asolv.set_matmul("f32") == "f32 (FMA)"
    assert np.array_equal(np.load(out), reduced)
    # bf16 keeps 8 significant bits: errors of a few parts in a thousand, never none.
    error = np.linalg.norm(reduced - exact) / np.linalg.norm(exact)
    assert 1e-4 < error < 2e-2, error
    with pytest.raises(ValueError, match="f32"):
        asolv.set_matmul("fp16")


def test_a_batch_is_encoded_as_its_frames_are_one_by_one(encoder):
    batch = frames(3, seed=2)
    together = encoder.encode(batch)
    alone = np.concatenate([encoder.encode(batch[i : i + 1]) for i in range(3)])
    np.testing.assert_allclose(together, alone, rtol=0, atol=1e-5)


def test_masks_give_each_pixel_a_merged_slot_or_the_background(encoder):
    labels = encoder.masks(frames(2, h=120, w=160))
    assert labels.shape == (2, 120, 160) and labels.dtype == np.uint8
    assert labels.max() <= 4


def test_non_contiguous_frames_are_read_as_their_values(encoder):
    batch = frames(2, seed=3)
    flipped = batch[:, ::-1]
    assert not flipped.flags["C_CONTIGUOUS"]
    assert np.array_equal(encoder.encode(flipped), encoder.encode(np.ascontiguousarray(flipped)))


def test_the_gil_is_released_while_encoding(encoder):
    batch = frames(16, seed=4)
    worker = threading.Thread(target=encoder.encode, args=(batch,))
    ticks = 0
    worker.start()
    started = time.perf_counter()
    while worker.is_alive():
        ticks += 1
    elapsed = time.perf_counter() - started
    worker.join()
    # Holding the GIL, the encode would leave this loop a tick per switch interval (5 ms).
    assert ticks > 20 * elapsed / 0.005, f"{ticks} ticks in {elapsed:.2f} s"


@pytest.mark.parametrize(
    "bad, error, words",
    [
        (np.zeros((1, 32, 32, 3), np.float64), TypeError, "uint8"),
        (np.zeros((32, 32, 3), np.uint8), ValueError, "(N, H, W, 3)"),
        (np.zeros((1, 32, 32, 4), np.uint8), ValueError, "(N, H, W, 3)"),
        (np.zeros((0, 32, 32, 3), np.uint8), ValueError, "(N, H, W, 3)"),
        ([[1, 2, 3]], TypeError, "list"),
    ],
)
def test_bad_frames_raise_a_clear_error(encoder, bad, error, words):
    with pytest.raises(error, match=None) as caught:
        encoder.encode(bad)
    assert words in str(caught.value)


def test_missing_weight_files_raise_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="backbone.pth"):
        asolv.Encoder.from_files(backbone=tmp_path / "backbone.pth", slots=tmp_path / "slots.pth")


def test_a_file_that_is_not_weights_raises_a_value_error(tmp_path):
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="junk.pth"):
        asolv.Encoder.from_files(backbone=junk, slots=junk)


def test_an_unknown_baseline_lists_the_known_ones():
    with pytest.raises(ValueError, match="resnet50, moco, byol, clip, dinov2, backbone-global"):
        asolv.Encoder.baseline("vc1")


def test_a_baseline_without_weights_warns_that_it_is_random():
    with pytest.warns(UserWarning, match="RANDOM"):
        byol = asolv.Encoder.baseline("byol", seed=3)
    # asolv's BYOL is a ResNet-18 trained on simulator videos (train-baseline byol).
    assert byol.dim == 512 and "random init" in byol.name
    with pytest.raises(ValueError, match="not slot masks"):
        byol.masks(frames(1, h=64, w=64))


def test_the_pooled_backbone_gives_one_vector_per_frame():
    pooled = asolv.Encoder.baseline("backbone-global")
    out = pooled.encode(frames(2, h=96, w=128))
    assert out.shape == (2, pooled.dim) == (2, 128)


def test_a_batch_of_zero_frames_is_refused():
    with pytest.raises(ValueError, match="batch must be at least 1"):
        asolv.Encoder(batch=0)
