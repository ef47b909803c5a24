"""TOTO's pouring task as a Gymnasium environment, ``asolv/TotoPour-v0``: a Franka Panda holding a
cup of 12 spheres pours them into a container on a table, simulated by asolv's MuJoCo 3.17
environment (the CLI's ``asolv eval`` and ``asolv replay`` run the same code).
"""

from __future__ import annotations

import numpy as np
import gymnasium as gym
from gymnasium import spaces

from . import _asolv

HORIZON = 2000
"""TOTO's episode length: an episode is truncated after this many actions."""
FULL_REWARD = 100.0
"""All 12 spheres in the container: the episode terminates."""
SPHERES = 12
CAMERA_SHAPE = (240, 320, 3)
CONTAINER_LIMIT = 2.0
"""A given container position must lie within 2 m of the world's origin on every axis."""


class PourEnv(gym.Env):
    """TOTO's pouring task.

    Observation, a dict: ``joints`` (7,) float64, the arm's joint angles; ``image`` (240, 320, 3)
    uint8, the task camera, with ``image=True``; ``container`` (3,) float64, the container's
    position, with ``privileged=True`` (what the paper's privileged policy is given).

    Action: (7,) in [-1, 1], TOTO's normalised absolute joint targets
    (``ctrl = mid + action * range`` over the actuators' control ranges), 5 physics steps each.

    Reward: TOTO's, 100 x the fraction of the spheres inside the container after the action.
    ``terminated`` when it reaches 100, ``truncated`` after 2000 actions.

    ``reset(seed=s)`` starts from the state asolv draws for episode seed ``s`` (the start of
    ``asolv eval --first-seed s``'s first rollout); a ``reset()`` without a seed draws the
    episode seed from the environment's ``np_random``. Options: ``{"init_index": i}`` starts from
    TOTO's i-th fixed evaluation state (``init_positions=`` names TOTO's
    ``init_positions.pickle``); ``{"state": {"tank_pos": (3,), "joints": (7,), "joint_vel": (7,)}}``
    from a given state.

    ``scene``: ``"asolv"`` (asolv's own geometry on TOTO's kinematics and dynamics) or
    ``"toto:DIR"`` (TOTO's original files). ``toto_reset=True`` resets as TOTO's
    ``_reset_with_states`` does to the letter (the spheres' bodies moved to the cup), as
    ``asolv replay`` does; by default the spheres reach the same places through their joints.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}  # 1 / (0.002 s x 5 physics steps)

    def __init__(self, render_mode=None, image=False, privileged=False, scene="asolv", init_positions=None, toto_reset=False):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: PourEnv renders rgb_array only")
        self.render_mode = render_mode
        self.image = bool(image)
        self.privileged = bool(privileged)
        self.toto_reset = bool(toto_reset)
        self._sim = _asolv.Sim(scene)
        self._init_positions = _asolv.load_init_positions(str(init_positions)) if init_positions is not None else None
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        # Finite bounds that hold: the Panda's revolute joints stay within their limits (under
        # 3.8 rad either way), the container stands on the table.
        observation = {"joints": spaces.Box(-2 * np.pi, 2 * np.pi, (7,), np.float64)}
        if self.image:
            observation["image"] = spaces.Box(0, 255, CAMERA_SHAPE, np.uint8)
        if self.privileged:
            observation["container"] = spaces.Box(-CONTAINER_LIMIT, CONTAINER_LIMIT, (3,), np.float64)
        self.observation_space = spaces.Dict(observation)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = dict(options or {})
        init_index = options.pop("init_index", None)
        state = options.pop("state", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}: PourEnv takes init_index or state")
        if init_index is not None and state is not None:
            raise ValueError("reset options: init_index or state, not both")
        if init_index is not None:
            if self._init_positions is None:
                raise ValueError("reset option init_index needs PourEnv(init_positions='.../init_positions.pickle')")
            if not 0 <= int(init_index) < len(self._init_positions):
                raise ValueError(f"init_index {init_index}: TOTO's file has starts 0..{len(self._init_positions) - 1}")
            tank_pos, joints, joint_vel = self._init_positions[int(init_index)]
            self._sim.reset_state(tank_pos, joints, joint_vel, self.toto_reset)
        elif state is not None:
            tank_pos = _vector(state.get("tank_pos"), 3, "state['tank_pos']")
            if max(abs(x) for x in tank_pos) > CONTAINER_LIMIT:
                raise ValueError(f"state['tank_pos'] {tank_pos} is more than {CONTAINER_LIMIT} m from the origin")
            joints = _vector(state.get("joints"), 7, "state['joints']")
            joint_vel = _vector(state.get("joint_vel", np.zeros(7)), 7, "state['joint_vel']")
            self._sim.reset_state(tank_pos, joints, joint_vel, self.toto_reset)
        else:
            episode_seed = seed if seed is not None else int(self.np_random.integers(2**63))
            tank_pos, joints, joint_vel = _asolv.initial_state(episode_seed)
            self._sim.reset_state(tank_pos, joints, joint_vel, self.toto_reset)
        return self._observation(), self._info()

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,):
            raise ValueError(f"action must have shape (7,), not {action.shape}")
        # The simulation refuses a non-finite action with a ValueError naming it.
        joints, reward, steps = self._sim.step(action.tolist())
        obs = self._observation(joints)
        return obs, reward, reward >= FULL_REWARD, steps >= HORIZON, self._info(reward, steps)

    def render(self):
        if self.render_mode == "rgb_array":
            return self._sim.render()
        return None

    def close(self):
        pass

    @property
    def container_position(self):
        """Where the container stands, (3,) float64."""
        return np.array(self._sim.tank_pos)

    def _observation(self, joints=None):
        obs = {"joints": np.array(self._sim.joints if joints is None else joints, dtype=np.float64)}
        if self.image:
            obs["image"] = self._sim.render()
        if self.privileged:
            obs["container"] = np.array(self._sim.tank_pos, dtype=np.float64)
        return obs

    def _info(self, reward=None, steps=None):
        reward = self._sim.reward if reward is None else reward
        return {"spheres_in_container": round(reward * SPHERES / FULL_REWARD), "steps": self._sim.steps if steps is None else steps}


def _vector(value, n, what):
    """``value`` as a list of ``n`` floats, or a ValueError naming what is wrong (the simulation
    refuses non-finite values itself)."""
    if value is None:
        raise ValueError(f"{what} is missing: expected {n} numbers")
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), not {array.shape}")
    return array.tolist()


def register():
    """Registers ``asolv/TotoPour-v0`` with Gymnasium (done on ``import asolv``)."""
    if "asolv/TotoPour-v0" not in gym.registry:
        gym.register(id="asolv/TotoPour-v0", entry_point="asolv.env:PourEnv")
