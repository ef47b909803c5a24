"""BC's windows and normalisation statistics as TOTO computes them, for checking asolv's.

TOTO's `FrankaDatasetTraj` keeps the trajectories whose last reward is > 0, takes a window at
every start in range(T - H + 1) (one window from step 0, padded with the last action, when
T <= H), stacks the inputs and flattened labels as float32 torch tensors, and its `get_stats`
takes `mean(0)` and the unbiased `std(0)`, a std below 1e-4 replaced by 1. This script
re-implements those steps (with torch when it is importable, else NumPy in float64 on the
float32 values, ddof=1).

    python scripts/toto_bc_stats.py --fixture
        (re)writes crates/asolv-eval/tests/fixtures/toto_bc/: a small TOTO-format pickle of
        synthetic trajectories and stats.json, the statistics of its windows at H = 4, which
        the Rust test `toto_bc.rs` compares with asolv's.
    python scripts/toto_bc_stats.py --check PICKLE POLICY_DIR [--horizon 10]
        compares the statistics in POLICY_DIR/policy.safetensors (a joints-only BC policy
        trained with --stride 1 on the dataset that `asolv export-toto` wrote to PICKLE)
        with TOTO's, and prints the largest differences.
"""
import argparse
import json
import pickle
import struct
from pathlib import Path

import numpy as np

FIXTURE = Path(__file__).resolve().parent.parent / "crates/asolv-eval/tests/fixtures/toto_bc"
FIXTURE_HORIZON = 4


def windows(trajectories, horizon):
    """TOTO's inputs (observations at each window's start) and flattened labels."""
    inputs, labels = [], []
    for traj in trajectories:
        if traj["rewards"][-1] <= 0:
            continue
        obs, act = traj["observations"], traj["actions"]
        T = act.shape[0]
        if T > horizon:
            for start in range(T - horizon + 1):
                inputs.append(obs[start])
                labels.append(act[start:start + horizon].reshape(-1))
        else:
            padded = np.concatenate([act, np.repeat(act[-1:], horizon - T, axis=0)], axis=0)
            inputs.append(obs[0])
            labels.append(padded.reshape(-1))
    return np.stack(inputs).astype(np.float32), np.stack(labels).astype(np.float32)


def stats(x):
    """(mean, std) of the columns of float32 x, as TOTO's get_stats on a torch tensor."""
    try:
        import torch
        t = torch.from_numpy(x).float()
        mean, std = t.mean(0).numpy(), t.std(0).numpy()
        how = f"torch {torch.__version__}"
    except ImportError:
        mean, std = x.astype(np.float64).mean(0), x.astype(np.float64).std(0, ddof=1)
        how = f"numpy {np.__version__} (float64, ddof=1)"
    std = np.where(std < 1e-4, 1.0, std)
    return mean.astype(np.float64), std.astype(np.float64), how


def synthetic():
    """Trajectories of lengths 9, 4 (= H), 2 (< H), 6 and a failed 7: observations[t, j] =
    sin(1 + i + t * 0.37 + j), actions[t, j] = cos(2 + i * 0.5 + t * 0.21 + j * 0.3); the last
    reward > 0 except for the failed one."""
    out = []
    for i, (T, success) in enumerate([(9, True), (4, True), (2, True), (6, True), (7, False)]):
        t, j = np.meshgrid(np.arange(T), np.arange(7), indexing="ij")
        rewards = np.zeros(T)
        rewards[-1] = 25.0 if success else 0.0
        out.append({
            "traj_id": f"traj_{i}",
            "observations": np.sin(1 + i + t * 0.37 + j).astype(np.float64),
            "actions": np.cos(2 + i * 0.5 + t * 0.21 + j * 0.3).astype(np.float32),
            "rewards": rewards,
            "terminated": np.eye(T)[-1],
        })
    return out


def write_fixture():
    FIXTURE.mkdir(parents=True, exist_ok=True)
    data = synthetic()
    with open(FIXTURE / "dataset.pickle", "wb") as f:
        pickle.dump(data, f, protocol=4)
    x, y = windows(data, FIXTURE_HORIZON)
    (inp_mean, inp_std, how), (out_mean, out_std, _) = stats(x), stats(y)
    record = {
        "horizon": FIXTURE_HORIZON, "windows": len(x), "computed_with": how,
        "inp_mean": inp_mean.tolist(), "inp_std": inp_std.tolist(),
        "out_mean": out_mean.tolist(), "out_std": out_std.tolist(),
    }
    (FIXTURE / "stats.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"{FIXTURE}: {len(data)} trajectories, {len(x)} windows at H = {FIXTURE_HORIZON}, stats by {how}")


def read_safetensors(path):
    raw = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        assert info["dtype"] == "F32", f"{name}: {info['dtype']}"
        a, b = info["data_offsets"]
        out[name] = np.frombuffer(raw[8 + n + a:8 + n + b], dtype="<f4").reshape(info["shape"])
    return out


def check(pickle_path, policy_dir, horizon):
    data = pickle.load(open(pickle_path, "rb"))
    x, y = windows(data, horizon)
    ours = read_safetensors(Path(policy_dir) / "policy.safetensors")
    (inp_mean, inp_std, how), (out_mean, out_std, _) = stats(x), stats(y)
    print(f"{len(data)} trajectories, {len(x)} windows at H = {horizon}; TOTO's statistics by {how}")
    worst = 0.0
    for name, theirs in [("inp_mean", inp_mean), ("inp_std", inp_std), ("out_mean", out_mean), ("out_std", out_std)]:
        mine = ours[name].astype(np.float64)
        assert mine.shape == theirs.shape, f"{name}: asolv {mine.shape}, TOTO {theirs.shape}"
        abs_diff = np.abs(mine - theirs)
        rel = abs_diff / np.maximum(np.abs(theirs), 1e-3)
        worst = max(worst, rel.max())
        print(f"{name}: max |difference| {abs_diff.max():.3g}, max relative {rel.max():.3g}")
    print(f"largest relative difference {worst:.3g}: {'within' if worst <= 1e-6 else 'NOT within'} 1e-6")
    return worst <= 1e-6


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--fixture", action="store_true")
    p.add_argument("--check", nargs=2, metavar=("PICKLE", "POLICY_DIR"))
    p.add_argument("--horizon", type=int, default=10)
    a = p.parse_args()
    if a.fixture:
        write_fixture()
    elif a.check:
        raise SystemExit(0 if check(*a.check, a.horizon) else 1)
    else:
        p.print_help()


if __name__ == "__main__":
    main()
