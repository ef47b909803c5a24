#!/usr/bin/env python3
"""Python side of `asolv bench-sim`: TOTO's environment loop (dm_pour.py-style: set ctrl from
the normalised action, 5 mj_step calls) and the task camera's rendering, on the same scene file,
with MuJoCo's Python bindings. Prints {"env_steps_per_second", "ms_per_frame"} as JSON.
Never needed by tests or CI.
"""
import argparse
import json
import math
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

MID = np.array([0.0, 0.25, 0.0, -1.555, 0.0, 0.295, -0.785])
RANGE = np.array([1.0, 0.75, 2.88, 1.505, 2.88, 1.875, 2.875])
START = np.array([0.0, 0.0, 0.0, -1.95, -0.25, 1.75, 0.7 - math.pi / 4])


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--xml", required=True)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--camera", default="newerview")
    args = p.parse_args()
    model = mujoco.MjModel.from_xml_path(args.xml)
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0
    data = mujoco.MjData(model)
    arm = [model.joint(f"panda0_joint{i + 1}").qposadr[0] for i in range(7)]
    spheres = [b for b in range(model.nbody) if model.body_jntnum[b] == 3 and model.body_parentid[b] == 0]
    tank = model.body("water_tank").id
    half = np.array([0.075, 0.075, 0.03])

    def reward():
        inside = np.all(np.abs(data.xpos[spheres] - model.body_pos[tank]) < half, axis=1)
        return 100.0 * inside.sum() / len(spheres)

    def reset():
        mujoco.mj_resetData(model, data)
        data.qpos[arm] = START
        mujoco.mj_forward(model, data)

    reset()
    t = time.perf_counter()
    for i in range(args.steps):
        a = np.array([math.sin((i * 7 + k) * 0.37) * 0.5 for k in range(7)])
        data.ctrl[:] = MID + np.clip(a, -1, 1) * RANGE
        for _ in range(5):
            mujoco.mj_step(model, data)
        reward()
    steps_per_second = args.steps / (time.perf_counter() - t)

    renderer = mujoco.Renderer(model, args.height, args.width)
    renderer.update_scene(data, args.camera)
    renderer.render()  # warm-up
    t = time.perf_counter()
    for _ in range(args.frames):
        renderer.update_scene(data, args.camera)
        renderer.render()
    ms_per_frame = 1000 * (time.perf_counter() - t) / args.frames
    print(json.dumps({"env_steps_per_second": steps_per_second, "ms_per_frame": ms_per_frame}))


if __name__ == "__main__":
    main()
