"""asolv.Dataset against what `asolv collect` wrote, and TOTO's pickle it writes."""

import pickle
import subprocess

import numpy as np
import pytest

import asolv


@pytest.fixture(scope="module")
def collected(cli, tmp_path_factory):
    """Two demonstrations (a success and a failure) with every 50th frame stored."""
    out = tmp_path_factory.mktemp("data") / "set"
    subprocess.run([cli, "collect", "--out", str(out), "--successes", "1", "--failures", "1", "--frame-every", "50"], check=True, capture_output=True)
    return out


def test_episodes_hold_the_collected_arrays(collected):
    data = asolv.Dataset(collected)
    assert len(data) == 2 == len(data.info["episodes"])
    assert sorted(e["success"] for e in data) == [False, True]
    for episode in data:
        t = episode["length"]
        assert episode["actions"].shape == (t, 7) and episode["joints"].shape == (t + 1, 7)
        assert episode["rewards"].shape == (t,) and episode["states"].shape == (t + 1, episode["state_size"])
        assert episode["final_reward"] == episode["rewards"][-1]
        assert np.array_equal(episode["actions"], np.load(collected / episode["dir"] / "actions.npy"))
        assert np.array_equal(episode["states"], np.load(collected / episode["dir"] / "states.npy"))
    assert np.array_equal(data[-1]["joints"], data[1]["joints"])


def test_frames_rendered_from_the_states_are_the_stored_frames(collected):
    data = asolv.Dataset(collected)
    episode = data[0]
    steps = list(range(0, episode["length"] + 1, 50))
    assert np.array_equal(data.frames(0, steps), episode["frames"])
    assert data.frames(0, [3]).shape == (1, 240, 320, 3)


def test_totos_pickle_holds_the_episodes(collected, tmp_path):
    data = asolv.Dataset(collected)
    path = tmp_path / "toto.pickle"
    assert data.to_toto(path) == 2
    with open(path, "rb") as f:
        trajectories = pickle.load(f)
    for trajectory, episode in zip(trajectories, data):
        assert np.array_equal(trajectory["observations"], episode["joints"][:-1])
        assert np.array_equal(trajectory["actions"], episode["actions"])
        assert np.array_equal(trajectory["rewards"], episode["rewards"])
        assert trajectory["terminated"][-1] == 1 and trajectory["terminated"][:-1].sum() == 0
        assert "images" not in trajectory


def test_bad_input_raises_a_clear_error(collected, tmp_path):
    with pytest.raises(FileNotFoundError, match="dataset.json"):
        asolv.Dataset(tmp_path / "nothing")
    data = asolv.Dataset(collected)
    with pytest.raises(IndexError, match="episode 2 of a dataset of 2"):
        data[2]
    with pytest.raises(TypeError):
        data["0"]
    with pytest.raises(IndexError, match="step"):
        data.frames(0, [data[0]["length"] + 1])
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "dataset.json").write_text("{")
    with pytest.raises(ValueError, match="not a dataset index"):
        asolv.Dataset(tmp_path / "broken")
