"""Simulator speed (simulated s per wall s, one core) and the expert's success rate.

    MUJOCO_GL=egl LP_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/bench_sim.py \
        [--episodes 3] [--success-seeds 100]

Physics alone: expert episodes with rendering off. Stereo rendering: the same with both
cameras rendered at 30 Hz (128x96); "recording" adds JPEG encoding in the Recorder.
LP_NUM_THREADS=1 keeps Mesa's llvmpipe on one thread, taskset on one core.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from rcmact_cli.sim.env import EnvConfig, EyeSimEnv  # noqa: E402
from rcmact_cli.sim.expert import run_expert_episode  # noqa: E402
from rcmact_cli.sim.recorder import Recorder  # noqa: E402


def speed(render: bool, record: bool, episodes: int, w: int, h: int) -> float:
    env = EyeSimEnv(EnvConfig(render=render, image_width=w, image_height=h))
    sim_s = wall = 0.0
    for i in range(episodes):
        rec = Recorder() if record else None
        t = time.perf_counter()
        run_expert_episode(env, [99, i], recorder=rec, render=render)
        wall += time.perf_counter() - t
        sim_s += env.t
    return sim_s / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--success-seeds", type=int, default=100)
    ap.add_argument("--size", default="128x96")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    out = {"physics_x_realtime": speed(False, False, a.episodes, w, h),
           "stereo_render_x_realtime": speed(True, False, a.episodes, w, h),
           "recording_x_realtime": speed(True, True, a.episodes, w, h)}
    env = EyeSimEnv(EnvConfig(render=False))
    causes: collections.Counter = collections.Counter()
    durations = []
    for s in range(a.success_seeds):
        r = run_expert_episode(env, [0, s], render=False)
        causes[r["outcome"].cause] += 1
        durations.append(r["task_duration_s"])
    if a.success_seeds:
        out["expert_success"] = causes["success"] / a.success_seeds
        out["expert_causes"] = dict(causes)
        out["task_duration_s"] = {"min": min(durations), "max": max(durations),
                                  "mean": sum(durations) / len(durations)}
    out["load_average_1min"] = os.getloadavg()[0]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
