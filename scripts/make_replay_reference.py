"""Reference for `asolv replay --scene toto:DIR`: the episodes of an input JSON replayed with TOTO's
environment semantics (toto_benchmark/sim/dm_pour.py, DMWaterPouringEnv: _reset_with_states,
step, reward) written out directly on MuJoCo's Python bindings, on the same model asolv's
`toto:DIR` scene loads (the expanded XML with the mug's 2.3.7 inertial pinned, as
../shared/toto-sim/README.md describes), or with `--as-loaded` the model that the
`toto-as-loaded:DIR` scene loads (the XML exactly as this MuJoCo reads it).

    asolv collect --scene toto:../shared/toto-sim --successes 2 --failures 1 --seed 7 --out /tmp/toto-ds
    python scripts/make_replay_reference.py --toto ../shared/toto-sim --from-dataset /tmp/toto-ds \
        --input crates/asolv-sim/tests/fixtures/replay/input.json \
        --output crates/asolv-sim/tests/fixtures/replay/reference.json
    python scripts/make_replay_reference.py --toto ../shared/toto-sim --as-loaded \
        --input crates/asolv-sim/tests/fixtures/replay/input.json \
        --output crates/asolv-sim/tests/fixtures/replay/reference_as_loaded.json

Input: {"episodes": [{"tank_pos": [3], "init_joints": [7], "init_qvel": [7] (optional),
"actions": [[7] x T]}]}. Output: {"mujoco", "episodes": [{"joints": [[7] x T], "rewards": [T],
"final_particles": [[3] x 12]}]}, as `asolv replay --json` prints it.
"""
import argparse
import json
import math
from pathlib import Path

import mujoco
import numpy as np

NUM_PARTICLES = 12
TANK_SIZE = np.array((0.15, 0.15, 0.06))
# Control at 100 Hz on a 500 Hz simulation: 5 physics steps per action.
CONTROL_TIMESTEP = 1.0 / 100
# The mug's inertial in MuJoCo 2.3.7 (asolv's toto scene pins it; see toto-sim/README.md).
MUG_MASS = 0.78067
MUG_INERTIAL_POS = [0.00018, 0.00042, -0.00232]
MUG_INERTIAL_QUAT = [0.03085, 0.69227, -0.02681, 0.72048]
MUG_DIAG_INERTIA = [1.0379e-3, 9.642e-4, 8.797e-4]


def load_model(toto_dir, as_loaded):
    model = mujoco.MjModel.from_xml_path(str(Path(toto_dir) / "franka_panda_pouring_expanded.xml"))
    if as_loaded:
        return model
    mug = model.body("mug_0").id
    model.body_mass[mug] = MUG_MASS
    model.body_ipos[mug] = MUG_INERTIAL_POS
    norm = math.sqrt(sum(x * x for x in MUG_INERTIAL_QUAT))
    model.body_iquat[mug] = [x / norm for x in MUG_INERTIAL_QUAT]
    model.body_inertia[mug] = MUG_DIAG_INERTIA
    return model


def reset_with_states(model, data, tank_pos, qpos, qvel):
    """TOTO's `_reset_with_states`."""
    mujoco.mj_resetData(model, data)
    for j in range(1, 8):
        data.joint(f"panda0_joint{j}").qpos = qpos[j - 1]
        data.joint(f"panda0_joint{j}").qvel = qvel[j - 1]
    data.joint("panda0_finger_joint1").qpos = 0.04
    data.joint("panda0_finger_joint2").qpos = 0.04
    model.body_pos[model.body("water_tank").id] = tank_pos
    mujoco.mj_forward(model, data)
    # The particles are the model's last bodies; each is moved (its body position, not its
    # joints) to where the mug is.
    mug_pos = data.body("mug_0").xpos
    for i in range(1, NUM_PARTICLES + 1):
        model.body_pos[-i] = mug_pos
    mujoco.mj_forward(model, data)


def reward(data, tank_pos):
    """TOTO's `reward`: 100 x the share of particles strictly inside the container's box."""
    p = data.xpos[-NUM_PARTICLES:, :]
    upper = TANK_SIZE / 2 + tank_pos
    lower = -TANK_SIZE / 2 + tank_pos
    inside = np.all((p < upper) & (p > lower), axis=1)
    return float(np.sum(inside) * 100 / NUM_PARTICLES)


def replay(model, episode):
    data = mujoco.MjData(model)
    mid = np.mean(model.actuator_ctrlrange, axis=1)
    rng = 0.5 * (model.actuator_ctrlrange[:, 1] - model.actuator_ctrlrange[:, 0])
    tank_pos = np.array(episode["tank_pos"], dtype=np.float64)
    qvel = episode.get("init_qvel", [0.0] * 7)
    reset_with_states(model, data, tank_pos, episode["init_joints"], qvel)
    substeps = int(CONTROL_TIMESTEP / model.opt.timestep)
    joints, rewards = [], []
    for action in episode["actions"]:
        for _ in range(substeps):
            data.ctrl[:] = mid + np.clip(action, -1.0, 1.0) * rng
            mujoco.mj_step(model, data)
        joints.append(data.qpos[:7].tolist())
        rewards.append(reward(data, tank_pos))
    return {"joints": joints, "rewards": rewards, "final_particles": data.xpos[-NUM_PARTICLES:, :].tolist()}


def input_from_dataset(dataset, max_steps):
    """The replay input for the episodes of an `asolv collect` folder (its recorded starts and
    actions), each cut at `max_steps`."""
    index = json.loads((Path(dataset) / "dataset.json").read_text())
    episodes = []
    for e in index["episodes"]:
        s = e["initial_state"]
        actions = np.load(Path(dataset) / e["dir"] / "actions.npy")[:max_steps]
        episodes.append({"tank_pos": s["tank_pos"], "init_joints": s["joints"], "init_qvel": s.get("joint_vel", [0.0] * 7),
                         "actions": actions.tolist()})
    return {"episodes": episodes}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--toto", required=True)
    p.add_argument("--input", required=True)
    p.add_argument("--output", required=True)
    p.add_argument("--from-dataset", help="first write --input from this `asolv collect` folder")
    p.add_argument("--max-steps", type=int, default=600)
    p.add_argument("--as-loaded", action="store_true", help="keep the mug's inertial as this MuJoCo computes it")
    args = p.parse_args()
    if args.from_dataset:
        Path(args.input).write_text(json.dumps(input_from_dataset(args.from_dataset, args.max_steps)))
    episodes = json.loads(Path(args.input).read_text())["episodes"]
    model = load_model(args.toto, args.as_loaded)
    out = {"mujoco": mujoco.__version__, "episodes": [replay(model, e) for e in episodes]}
    Path(args.output).write_text(json.dumps(out))
    for i, e in enumerate(out["episodes"]):
        print(f"episode {i}: {len(e['rewards'])} steps, final reward {e['rewards'][-1]}, max {max(e['rewards'])}")


if __name__ == "__main__":
    main()
