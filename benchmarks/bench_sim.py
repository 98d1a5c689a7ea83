"""Simulator speed (simulated s per wall s, one core) and the expert's success rate.

    MUJOCO_GL=egl LP_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/bench_sim.py \
        [--episodes 3] [--success-seeds 100] [--rig paper|ideal] [--command-episodes 10] \
        [--baseline DIR [--rounds 2]]

Physics alone: expert episodes with rendering off. Stereo rendering: the same with both
cameras rendered at 30 Hz (128x96); "recording" adds JPEG encoding in the Recorder.
The whole command: `rcmact simulate demos --episodes N --workers 1` run as a process,
start-up and HDF5 writing included, against the recorded episode time it wrote (the span
of each file's proprio stamps: the task part, what a policy trains on). With --baseline,
a second checkout's code (DIR, run through PYTHONPATH with this interpreter and packages)
runs the same command alternately with this one's, --rounds times each (A B B A ...), so
both meet the same machine load; each side reports its fastest run and the speed-up is
their ratio. LP_NUM_THREADS=1 keeps Mesa's llvmpipe on one thread, taskset on one core.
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


def whole_command(episodes: int, rig: str, tree: str | None = None) -> dict:
    """`rcmact simulate demos --episodes N --workers 1 --rig RIG` as the user runs it (with the
    code of checkout `tree` when given)."""
    rcmact = Path(sys.executable).with_name("rcmact")
    env = dict(os.environ, **({"PYTHONPATH": str(Path(tree).resolve())} if tree else {}))
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        subprocess.run([str(rcmact), "simulate", "demos", "--episodes", str(episodes), "--workers", "1",
                        "--rig", rig, "--out", tmp, "--json"], check=True, capture_output=True, env=env,
                       cwd=tmp)
        wall = time.perf_counter() - t
        recorded = 0.0
        for p in sorted(Path(tmp).glob("ep_*.h5")):
            with h5py.File(p) as f:
                ts = f["proprio/t_ns"][()]
                recorded += (ts[-1] - ts[0]) / 1e9
    t = time.perf_counter()
    subprocess.run([str(rcmact), "simulate", "demos", "--help"], check=True, capture_output=True, env=env)
    startup = time.perf_counter() - t
    return {"episodes": episodes, "wall_s": wall, "recorded_s": recorded, "x_recorded_time": recorded / wall,
            "startup_s": startup, "load_average_1min": os.getloadavg()[0]}


def against_baseline(episodes: int, rig: str, baseline: str, rounds: int) -> dict:
    """The whole command from this checkout and from `baseline`, alternately: each side's fastest run."""
    runs: dict[str, list[dict]] = {"this": [], "baseline": []}
    for r in range(rounds):
        for side in (("baseline", "this") if r % 2 == 0 else ("this", "baseline")):
            runs[side].append(whole_command(episodes, rig, baseline if side == "baseline" else None))
    best = {k: min(v, key=lambda x: x["wall_s"]) for k, v in runs.items()}
    return {"whole_command": best["this"], "whole_command_baseline": {**best["baseline"], "tree": baseline},
            "speedup_vs_baseline": best["baseline"]["wall_s"] / best["this"]["wall_s"],
            "runs_wall_s": {k: [round(x["wall_s"], 2) for x in v] for k, v in runs.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--success-seeds", type=int, default=100)
    ap.add_argument("--size", default="128x96")
    ap.add_argument("--rig", default="paper", help="Rig profile (paper or ideal).")
    ap.add_argument("--command-episodes", type=int, default=10,
                    help="Episodes of the whole-command run (0: skip it).")
    ap.add_argument("--baseline", help="Another checkout whose whole command runs alternately with this one's.")
    ap.add_argument("--rounds", type=int, default=2, help="Whole-command runs per side with --baseline.")
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    out = {"rig": a.rig, "physics_x_realtime": speed(False, False, a.episodes, w, h, a.rig),
           "stereo_render_x_realtime": speed(True, False, a.episodes, w, h, a.rig),
           "recording_x_realtime": speed(True, True, a.episodes, w, h, a.rig)}
    if a.command_episodes and a.baseline:
        out.update(against_baseline(a.command_episodes, a.rig, a.baseline, a.rounds))
    elif a.command_episodes:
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
