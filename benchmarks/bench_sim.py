"""Simulator speed (simulated s per wall s, one core) and the expert's success rate.

    MUJOCO_GL=egl LP_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/bench_sim.py \
        [--episodes 3] [--success-seeds 100] [--rig paper|ideal] [--command-episodes 10]

Physics alone: expert episodes with rendering off. Stereo rendering: the same with both
cameras rendered at 30 Hz (128x96); "recording" adds JPEG encoding in the Recorder.
The whole command: `rcmact simulate demos --episodes N --workers 1` run as a process,
start-up and HDF5 writing included, against the recorded episode time it wrote (the span
of each file's proprio stamps: the task part, what a policy trains on), and the same
against every simulated second (fiducial touches included). LP_NUM_THREADS=1 keeps Mesa's
llvmpipe on one thread, taskset on one core.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import h5py  # noqa: E402

from rcmact_cli.sim.env import EnvConfig, EyeSimEnv  # noqa: E402
from rcmact_cli.sim.expert import ExpertConfig, run_expert_episode  # noqa: E402
from rcmact_cli.sim.recorder import Recorder  # noqa: E402
from rcmact_cli.sim.rig import rig_profile  # noqa: E402
from rcmact_cli.stages.simulate import DemosConfig  # noqa: E402


def speed(render: bool, record: bool, episodes: int, w: int, h: int, rig: str) -> float:
    env = EyeSimEnv(EnvConfig(render=render, image_width=w, image_height=h, rig=rig_profile(rig)))
    sim_s = wall = 0.0
    for i in range(episodes):
        rec = Recorder() if record else None
        t = time.perf_counter()
        run_expert_episode(env, [99, i], recorder=rec, render=render)
        wall += time.perf_counter() - t
        sim_s += env.t
    return sim_s / wall


def whole_command(episodes: int, rig: str) -> dict:
    """`rcmact simulate demos --episodes N --workers 1 --rig RIG` as the user runs it."""
    rcmact = Path(sys.executable).with_name("rcmact")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        subprocess.run([str(rcmact), "simulate", "demos", "--episodes", str(episodes), "--workers", "1",
                        "--rig", rig, "--out", tmp, "--json"], check=True, capture_output=True)
        wall = time.perf_counter() - t
        recorded = 0.0
        for p in sorted(Path(tmp).glob("ep_*.h5")):
            with h5py.File(p) as f:
                ts = f["proprio/t_ns"][()]
                recorded += (ts[-1] - ts[0]) / 1e9
    t = time.perf_counter()
    subprocess.run([str(rcmact), "simulate", "demos", "--help"], check=True, capture_output=True)
    startup = time.perf_counter() - t
    return {"episodes": episodes, "wall_s": wall, "recorded_s": recorded, "x_recorded_time": recorded / wall,
            "startup_s": startup}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--success-seeds", type=int, default=100)
    ap.add_argument("--size", default="128x96")
    ap.add_argument("--rig", default="paper", help="Rig profile (paper or ideal).")
    ap.add_argument("--command-episodes", type=int, default=10,
                    help="Episodes of the whole-command run (0: skip it).")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    out = {"rig": a.rig, "physics_x_realtime": speed(False, False, a.episodes, w, h, a.rig),
           "stereo_render_x_realtime": speed(True, False, a.episodes, w, h, a.rig),
           "recording_x_realtime": speed(True, True, a.episodes, w, h, a.rig)}
    if a.command_episodes:
        out["whole_command"] = whole_command(a.command_episodes, a.rig)
    env = EyeSimEnv(EnvConfig(render=False, rig=rig_profile(a.rig)))
    demo_expert = ExpertConfig(dart_noise_mm=DemosConfig.dart_noise_mm)  # as `simulate demos` runs it
    causes: collections.Counter = collections.Counter()
    durations = []
    for s in range(a.success_seeds):
        r = run_expert_episode(env, [0, s], demo_expert, render=False)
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
