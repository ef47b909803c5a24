#!/usr/bin/env python3
"""What Python costs on top of asolv's Rust code, for the `asolv` package: a benchmark, not a
test (it asserts nothing). Prints a Markdown table, or JSON with --json.

- Environment: the same loop as `asolv bench-sim` (a fixed wavy action sequence, a reset when an
  episode ends, joints-only observations) through `asolv.PourEnv`'s Gymnasium API, beside the
  Rust environment and MuJoCo's own Python bindings running it, both timed by
  `asolv bench-sim --json` in this run. Python's overhead is the share of a PourEnv step not
  spent in the Rust step.
- Encoding: `asolv.Encoder().encode` on camera frames, against the forward passes inside that
  call: the overhead is the rest (checking and copying the frames in, the array out).

Needs the package installed (pip install ./python) and the CLI (ASOLV_BIN, else
target/release/asolv). The goals (issue 24): environment overhead under 10% of a step,
encoding overhead under 5% of the forward pass.
"""

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import asolv

REPO = Path(__file__).resolve().parents[1]


def cpu_name():
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def python_env_steps_per_second(steps):
    """bench-sim's loop, through asolv.PourEnv: action i, joint k = 0.5 sin(0.37 (7 i + k))."""
    env = asolv.PourEnv()
    env.reset(seed=0)
    actions = [np.array([math.sin((i * 7 + k) * 0.37) * 0.5 for k in range(7)], np.float32) for i in range(steps)]
    started = time.perf_counter()
    for i, action in enumerate(actions):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset(seed=i)
    return steps / (time.perf_counter() - started)


def encode_times(frames, runs):
    """Median seconds of the whole encode call and of its forward passes."""
    encoder = asolv.Encoder()
    encoder.encode(frames[:1])  # warm-up
    calls, forwards = [], []
    for _ in range(runs):
        started = time.perf_counter()
        _, forward = encoder._encode_timed(frames)
        calls.append(time.perf_counter() - started)
        forwards.append(forward)
    return float(np.median(calls)), float(np.median(forwards))


def camera_frames(n):
    env = asolv.PourEnv(image=True)
    obs, _ = env.reset(seed=0)
    frames = [obs["image"]]
    while len(frames) < n:
        obs, *_ = env.step(env.action_space.sample())
        frames.append(obs["image"])
    return np.stack(frames)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=4000, help="environment steps timed")
    p.add_argument("--repeats", type=int, default=5, help="alternated runs of each loop (medians are reported)")
    p.add_argument("--frames", type=int, default=16, help="frames per encode call")
    p.add_argument("--runs", type=int, default=5, help="timed encode calls (the median is reported)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    cli = os.environ.get("ASOLV_BIN") or str(REPO / "target" / "release" / "asolv")
    if not Path(cli).is_file():
        sys.exit(f"no asolv CLI at {cli}: cargo build --release -p asolv, or set ASOLV_BIN")

    # Alternated and repeated, medians: the three loops see the same machine load.
    rust, mujoco_python, through_python = [], [], []
    for _ in range(args.repeats):
        bench_sim = subprocess.run([cli, "bench-sim", "--steps", str(args.steps), "--frames", "1", "--python", sys.executable, "--json"], check=True, capture_output=True, text=True)
        sim = json.loads(bench_sim.stdout)
        rust.append(sim["asolv"]["env_steps_per_second"])
        if sim.get("python"):
            mujoco_python.append(sim["python"]["env_steps_per_second"])
        through_python.append(python_env_steps_per_second(args.steps))
    rust, through_python = float(np.median(rust)), float(np.median(through_python))
    mujoco_python = float(np.median(mujoco_python)) if mujoco_python else None
    call, forward = encode_times(camera_frames(args.frames), args.runs)

    report = {
        "cpu": cpu_name(),
        "mujoco": asolv.MUJOCO_VERSION,
        "repeats": args.repeats,
        "env_steps_per_second": {"asolv_python": through_python, "asolv_rust": rust, "mujoco_python": mujoco_python},
        # The share of a PourEnv step that is Python's: 1 - (Rust step time / PourEnv step time).
        "env_python_overhead": 1.0 - through_python / rust,
        "encode": {"frames": args.frames, "call_seconds": call, "forward_seconds": forward},
        # What the call costs beyond its forward passes, as a share of them.
        "encode_python_overhead": call / forward - 1.0,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    steps = report["env_steps_per_second"]
    print(f"{report['cpu']}, MuJoCo {report['mujoco']}\n")
    print("| | steps/s | against the Rust env |\n|---|---:|---:|")
    print(f"| asolv.PourEnv (Gymnasium API, Python) | {through_python:.0f} | {through_python / rust:.2f} |")
    print(f"| asolv's Rust env (bench-sim) | {rust:.0f} | 1.00 |")
    if mujoco_python:
        print(f"| MuJoCo's Python bindings, same loop | {mujoco_python:.0f} | {mujoco_python / rust:.2f} |")
    print(f"\nPython's share of a PourEnv step: {100 * report['env_python_overhead']:.1f}% (goal under 10%)")
    print(f"encode of {args.frames} frames: {1000 * call:.0f} ms, of which forward passes {1000 * forward:.0f} ms: "
          f"Python costs {100 * report['encode_python_overhead']:.2f}% of the forward pass (goal under 5%)")


if __name__ == "__main__":
    main()
