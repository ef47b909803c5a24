"""Reference for `asolv eval-seg`'s ground truth: MuJoCo's own segmentation renderer (geom ids
per pixel, drawn by OpenGL) on stored states of asolv's scene, each geom grouped into the scene's
objects by the names of its body and that body's ancestors. asolv's ground truth is a ray cast
per pixel centre and its own body -> object rule (`PourEnv::object_of_body`); the test
`crates/asolv-sim/tests/segmentation.rs` compares the two on these states.

    asolv collect --out /tmp/seg-ds --successes 2 --failures 1 --seed 5
    asolv bench-sim --python PY     # writes asolv_pouring.xml to the temp dir
    PY scripts/make_segmentation_reference.py --xml /tmp/asolv_pouring.xml --dataset /tmp/seg-ds \
        --out crates/asolv-sim/tests/fixtures/segmentation

PY: a Python with mujoco==3.17.0 and numpy. Output: `states.json` ({"mujoco", "states":
[{"episode", "step", "tank_pos", "physics"}]}, the states as asolv stores them) and
`objects.npy` (states, 240, 320) uint8: 0 background (floor, table, sky), 1 robot, 2 cup,
3 container, 4 spheres.
"""
import argparse
import json
from pathlib import Path

import mujoco
import numpy as np

OBJECTS = {"background": 0, "robot": 1, "cup": 2, "container": 3, "spheres": 4}
STEPS = (0, 250, 420, 600)


def body_object(model, body):
    """The object a body belongs to, by names: the spheres (`sphere_*`), the container
    (`water_tank` and below), the cup (`mug_0` and below), the robot (the rest of the tree
    under `panda0_link0`), background otherwise."""
    if model.body(body).name.startswith("sphere_"):
        return OBJECTS["spheres"]
    names = []
    b = body
    while b != 0:
        names.append(model.body(b).name)
        b = model.body_parentid[b]
    for name, obj in (("water_tank", "container"), ("mug_0", "cup"), ("panda0_link0", "robot")):
        if name in names:
            return OBJECTS[obj]
    return OBJECTS["background"]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--xml", required=True)
    p.add_argument("--dataset", required=True)
    p.add_argument("--out", required=True)
    args = p.parse_args()
    model = mujoco.MjModel.from_xml_path(args.xml)
    data = mujoco.MjData(model)
    geom_object = np.array([body_object(model, model.geom_bodyid[g]) for g in range(model.ngeom)], dtype=np.uint8)
    renderer = mujoco.Renderer(model, 240, 320)
    renderer.enable_segmentation_rendering()
    tank = model.body("water_tank").id
    index = json.loads((Path(args.dataset) / "dataset.json").read_text())
    states, maps = [], []
    for e in index["episodes"]:
        tank_pos = e["initial_state"]["tank_pos"]
        physics = np.load(Path(args.dataset) / e["dir"] / "states.npy")
        for step in STEPS:
            if step >= len(physics):
                continue
            model.body_pos[tank] = tank_pos
            mujoco.mj_setState(model, data, physics[step], mujoco.mjtState.mjSTATE_INTEGRATION)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera="newerview")
            seg = renderer.render()  # (H, W, 2): object id, object type; -1 where nothing is drawn
            ids, types = seg[..., 0], seg[..., 1]
            geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
            objects = np.zeros(ids.shape, dtype=np.uint8)
            objects[geom] = geom_object[ids[geom]]
            states.append({"episode": e["dir"], "step": step, "tank_pos": tank_pos, "physics": physics[step].tolist()})
            maps.append(objects)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "states.json").write_text(json.dumps({"mujoco": mujoco.__version__, "states": states}))
    np.save(out / "objects.npy", np.stack(maps))
    for s, m in zip(states, maps):
        shares = {k: round(float((m == v).mean()), 4) for k, v in OBJECTS.items()}
        print(s["episode"], s["step"], shares)


if __name__ == "__main__":
    main()
