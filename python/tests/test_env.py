"""asolv.PourEnv by Gymnasium's own checks, against the CLI's `asolv replay`, and its errors."""

import json
import os
import subprocess
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import SyncVectorEnv

import asolv


def wavy_actions(n, seed):
    """A smooth, reproducible action sequence that moves every joint (values in [-0.6, 0.6])."""
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, 7)
    t = np.arange(n)[:, None]
    return 0.6 * np.sin(0.02 * t + phase)


def test_gymnasiums_env_checker_passes_without_warnings():
    env = gym.make("asolv/TotoPour-v0", render_mode="rgb_array", image=True, privileged=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []


def test_observations_hold_what_was_asked_for():
    env = asolv.PourEnv(image=True, privileged=True, render_mode="rgb_array")
    obs, info = env.reset(seed=1_000_000)
    assert set(obs) == {"joints", "image", "container"}
    assert obs["joints"].shape == (7,) and obs["image"].shape == (240, 320, 3) and obs["image"].dtype == np.uint8
    assert np.array_equal(obs["container"], env.container_position)
    assert np.array_equal(obs["image"], env.render())
    assert info == {"spheres_in_container": 0, "steps": 0}
    assert set(asolv.PourEnv().reset(seed=0)[0]) == {"joints"}


def test_a_seeded_reset_starts_where_asolv_draws_that_seed():
    tank_pos, joints, _ = asolv._asolv.initial_state(1_000_000)
    env = asolv.PourEnv(privileged=True)
    obs, _ = env.reset(seed=1_000_000)
    assert np.array_equal(obs["container"], tank_pos)
    assert np.allclose(obs["joints"], joints, atol=1e-12)
    assert not np.array_equal(env.reset(seed=1_000_001)[0]["container"], tank_pos)


def test_the_same_seed_and_actions_give_the_same_episode():
    def run():
        env = asolv.PourEnv(privileged=True)
        env.reset(seed=7)
        env.reset()  # the next episode: its seed drawn from np_random
        return [env.step(a)[:2] for a in wavy_actions(60, 1)]

    first, second = run(), run()
    for (o1, r1), (o2, r2) in zip(first, second):
        assert np.array_equal(o1["joints"], o2["joints"]) and np.array_equal(o1["container"], o2["container"]) and r1 == r2


def test_one_action_is_10_ms_as_render_fps_says():
    env = asolv.PourEnv()
    env.reset(seed=0)
    env.step(np.zeros(7, np.float32))
    assert env._sim.time == pytest.approx(1.0 / env.metadata["render_fps"], abs=1e-12)


def test_a_vector_of_8_copies_runs_each_as_its_own_seed():
    vector = SyncVectorEnv([lambda: asolv.PourEnv(privileged=True) for _ in range(8)])
    obs, _ = vector.reset(seed=100)
    assert obs["joints"].shape == (8, 7) and obs["container"].shape == (8, 3)
    single = asolv.PourEnv(privileged=True)
    for i in range(8):
        assert np.array_equal(obs["container"][i], single.reset(seed=100 + i)[0]["container"])
    actions = wavy_actions(20, 2).astype(np.float32)
    for a in actions:
        obs, rewards, terminated, truncated, _ = vector.step(np.tile(a, (8, 1)))
    assert rewards.shape == (8,) and terminated.shape == (8,) and not truncated.any()
    single.reset(seed=103)
    for a in actions:
        last = single.step(a)[0]
    assert np.array_equal(obs["joints"][3], last["joints"])


TOTO_SIM = os.environ.get("ASOLV_TOTO_SIM")
SCENES = ["asolv", pytest.param(f"toto:{TOTO_SIM}", marks=pytest.mark.skipif(TOTO_SIM is None, reason="needs TOTO's files (ASOLV_TOTO_SIM)"), id="toto")]


@pytest.mark.parametrize("scene", SCENES)
def test_steps_equal_asolv_replay_on_the_same_actions(cli, tmp_path, scene):
    episodes = []
    for k in range(2):
        tank_pos, joints, joint_vel = asolv._asolv.initial_state(500 + k)
        episodes.append({"tank_pos": tank_pos, "init_joints": joints, "init_qvel": joint_vel, "actions": wavy_actions(300, k).tolist()})
    path = tmp_path / "replay.json"
    path.write_text(json.dumps({"episodes": episodes}))
    out = subprocess.run([cli, "replay", "--scene", scene, "--input", str(path), "--json"], check=True, capture_output=True, text=True)
    replayed = json.loads(out.stdout)["episodes"]
    env = asolv.PourEnv(scene=scene, toto_reset=True)
    for episode, reference in zip(episodes, replayed):
        env.reset(options={"state": {"tank_pos": episode["tank_pos"], "joints": episode["init_joints"], "joint_vel": episode["init_qvel"]}})
        joints, rewards = [], []
        for a in episode["actions"]:
            obs, reward, *_ = env.step(np.array(a))
            joints.append(obs["joints"])
            rewards.append(reward)
        assert np.array_equal(np.array(joints), np.array(reference["joints"]))
        assert rewards == reference["rewards"]


def test_the_expert_pours_in_the_env_as_it_did_when_collected(cli, tmp_path):
    """A collected demonstration's actions, replayed from its start, give its stored joints
    and rewards bit for bit, and `terminated` when all 12 spheres are in."""
    data = tmp_path / "data"
    subprocess.run([cli, "collect", "--out", str(data), "--successes", "1", "--failures", "0"], check=True, capture_output=True)
    episode = asolv.Dataset(data)[0]
    start = episode["initial_state"]
    env = asolv.PourEnv()
    env.reset(options={"state": {"tank_pos": start["tank_pos"], "joints": start["joints"], "joint_vel": start["joint_vel"]}})
    for t, a in enumerate(episode["actions"]):
        obs, reward, terminated, truncated, info = env.step(a)
        assert np.array_equal(obs["joints"], episode["joints"][t + 1]) and reward == episode["rewards"][t]
    assert reward == episode["final_reward"] > 0
    assert terminated == (reward == 100.0) and not truncated
    assert info["spheres_in_container"] == round(reward * 12 / 100)


@pytest.mark.skipif(TOTO_SIM is None, reason="needs TOTO's init_positions.pickle (ASOLV_TOTO_SIM)")
def test_totos_fixed_starts_are_read_from_its_pickle():
    pickle = Path(TOTO_SIM) / "init_positions.pickle"
    starts = asolv._asolv.load_init_positions(str(pickle))
    env = asolv.PourEnv(privileged=True, init_positions=pickle)
    for i in (0, len(starts) - 1):
        obs, _ = env.reset(options={"init_index": i})
        assert np.array_equal(obs["container"], starts[i][0])
        assert np.allclose(obs["joints"], starts[i][1], atol=1e-12)
    with pytest.raises(ValueError, match="init_index"):
        env.reset(options={"init_index": len(starts)})


@pytest.mark.parametrize(
    "action, words",
    [
        (np.full(7, np.nan), "finite"),
        (np.zeros(6), r"shape \(7,\)"),
        (np.zeros((1, 7)), r"shape \(7,\)"),
    ],
)
def test_bad_actions_raise_a_clear_error(action, words):
    env = asolv.PourEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=words):
        env.step(action)


def test_bad_settings_raise_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="unknown scene"):
        asolv.PourEnv(scene="mars")
    with pytest.raises(ValueError, match="rgb_array"):
        asolv.PourEnv(render_mode="human")
    with pytest.raises(FileNotFoundError):
        asolv.PourEnv(init_positions=tmp_path / "none.pickle")
    env = asolv.PourEnv()
    with pytest.raises(ValueError, match="init_positions"):
        env.reset(options={"init_index": 0})
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"tank": 1})
    with pytest.raises(ValueError, match="tank_pos"):
        env.reset(options={"state": {"tank_pos": [9.0, 0.0, 0.5], "joints": np.zeros(7)}})
    with pytest.raises(ValueError, match="non-finite"):
        env.reset(options={"state": {"tank_pos": [0.4, 0.0, 0.55], "joints": [np.nan] * 7}})
