"""Makes the small TOTO-format dataset pickles in crates/asolv-data/tests/fixtures/, written by
Python's own pickle and NumPy (protocols 2 and 4), and, given a pickle written by asolv, checks
that Python reads it back as the expected list of dicts of arrays.

    python scripts/make_toto_fixtures.py                 # (re)write the fixtures
    python scripts/make_toto_fixtures.py --check FILE    # check a file asolv wrote
"""
import argparse
import pickle
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent.parent / "crates/asolv-data/tests/fixtures"


def trajectories():
    """Two trajectories whose values the Rust test recomputes: observations[t, j] = t + j / 10,
    actions = -observations, rewards 0 until the last step (100 / 12 * 3), images[t, y, x, c]
    = (t * 31 + y * 7 + x * 3 + c) % 256."""
    out = []
    for i, T in enumerate([5, 3]):
        obs = np.array([[t + j / 10 for j in range(7)] for t in range(T)], dtype=np.float64)
        rewards = np.zeros(T)
        rewards[-1] = 100.0 / 12 * 3 * (1 - i)
        t, y, x, c = np.meshgrid(np.arange(T), np.arange(4), np.arange(6), np.arange(3), indexing="ij")
        images = ((t * 31 + y * 7 + x * 3 + c) % 256).astype(np.uint8)
        out.append({
            "traj_id": f"traj_{i}",
            "observations": obs,
            "actions": (-obs).astype(np.float32),
            "rewards": rewards,
            "terminated": np.eye(T)[-1],
            "images": images,
        })
    return out


def check(path):
    data = pickle.load(open(path, "rb"))
    assert isinstance(data, list) and data, "a non-empty list"
    for d in data:
        T = len(d["actions"])
        assert d["observations"].shape == (T, 7) and d["observations"].dtype == np.float64
        assert d["actions"].shape == (T, 7) and d["rewards"].shape == (T,)
        assert d["terminated"][-1] == 1 and d["terminated"][:-1].sum() == 0
        if "images" in d:
            assert d["images"].dtype == np.uint8 and d["images"].shape[0] == T and d["images"].shape[3] == 3
    print(f"{path}: {len(data)} trajectories, lengths {[len(d['actions']) for d in data]}, keys {sorted(data[0])}: ok")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--check")
    a = p.parse_args()
    if a.check:
        check(a.check)
        return
    OUT.mkdir(parents=True, exist_ok=True)
    for proto in (2, 4):
        with open(OUT / f"toto_dataset_p{proto}.pickle", "wb") as f:
            pickle.dump(trajectories(), f, protocol=proto)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
