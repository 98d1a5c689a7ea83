"""Where the wall seconds of `rcmact simulate demos` go, timed part by part inside one process.

    MUJOCO_GL=egl LP_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/sim_breakdown.py \
        [--episodes 3] [--rig paper|ideal]

Runs the command's own entry point (`rcmact_cli.cli.main`) with --workers 1 and times, each
exclusive of the parts nested in it: the imports, the env's set-up, MuJoCo physics steps (at
reset, during the fiducial touches, during the task), the rest of the fiducial touches, the
cameras' rendering, JPEG encoding and HDF5 writing; what is left is the task's Python control
step (controller, grasp rules, contacts, truth, recorder). Another checkout's code can be timed
alike by putting it first on PYTHONPATH. Interpreter start-up (~0.1 s) is not counted.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import io
import json
import os
import sys
import tempfile
import time

T0 = time.perf_counter()
os.environ.setdefault("MUJOCO_GL", "egl")

import rcmact_cli.cli as cli  # noqa: E402

IMPORTS_S = time.perf_counter() - T0

from rcmact_cli.sim import env as sim_env  # noqa: E402
from rcmact_cli.sim import recorder as sim_recorder  # noqa: E402

SECONDS: collections.Counter = collections.Counter()
OPEN: list[str] = []  # the timed parts now running, innermost last


def _charge(label: str, dt: float) -> None:
    SECONDS[label] += dt
    if OPEN:
        SECONDS[OPEN[-1]] -= dt  # exclusive times: the enclosing part does not count it again


def timed(owner, name: str, label: str) -> None:
    """Replace owner.name by a wrapper that charges its wall time to `label`."""
    fn = getattr(owner, name)

    def wrapper(*args, **kwargs):
        OPEN.append(label)
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            OPEN.pop()
            _charge(label, time.perf_counter() - t)

    setattr(owner, name, wrapper)


class TimedMujoco:
    """The mujoco module with mj_step charged to physics, by the part it runs in."""

    def __init__(self, mj):
        self._mj = mj

    def __getattr__(self, name):
        return getattr(self._mj, name)

    def mj_step(self, *args, **kwargs):
        t = time.perf_counter()
        self._mj.mj_step(*args, **kwargs)
        _charge(f"physics ({OPEN[-1] if OPEN else 'task'})", time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--rig", default="paper")
    a = ap.parse_args()
    init = sim_env.EyeSimEnv.__init__

    def env_init(self, *args, **kwargs):
        t = time.perf_counter()
        init(self, *args, **kwargs)
        SECONDS["env set-up"] += time.perf_counter() - t
        self.mj = TimedMujoco(self.mj)

    sim_env.EyeSimEnv.__init__ = env_init
    timed(sim_env.EyeSimEnv, "reset", "reset")
    timed(sim_env.EyeSimEnv, "touch_fiducials", "fiducial touches")
    timed(sim_env.EyeSimEnv, "_render", "rendering")
    timed(sim_recorder, "encode_jpeg", "JPEG")
    timed(sim_recorder.Recorder, "write", "HDF5 writing")
    with tempfile.TemporaryDirectory() as tmp:
        sys.argv = ["rcmact", "simulate", "demos", "--episodes", str(a.episodes), "--workers", "1",
                    "--rig", a.rig, "--out", os.path.join(tmp, "out"), "--json"]
        t = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
            cli.main()
        run_s = time.perf_counter() - t
    out = {"code": os.path.dirname(os.path.dirname(cli.__file__)), "rig": a.rig, "episodes": a.episodes,
           "imports": IMPORTS_S, **SECONDS,
           "task steps: control, contacts, truth, recorder": run_s - sum(SECONDS.values()),
           "total": time.perf_counter() - T0, "load_average_1min": os.getloadavg()[0]}
    print(json.dumps({k: round(v, 2) if isinstance(v, float) else v for k, v in out.items()}, indent=1))


if __name__ == "__main__":
    main()
