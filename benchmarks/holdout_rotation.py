"""Table II's hold-out rows against the robot/eye rotation model: isotropic, or tilt and turn apart.

    .venv/bin/python benchmarks/holdout_rotation.py [--split 18,18 12,24 ...] [--episodes 1000]

The rotation's size is set from the 1-fiducial row, the touch errors from the 3-fiducial row.
The paper rig draws the rotation vector with 12 deg about each horizontal axis and 24 deg about
the vertical (`--split 12,24`); 18,18 is the same size drawn alike about every axis. The
2-fiducial row is then what the dimple layout gives: with fiducials 1 and 2 fitted, the turn about the line through them is
unobserved, and fiducial 3 moves by that turn times its distance from the line. Here the
rotation vector is drawn with std TILT about the two horizontal axes and YAW about the
vertical (a robot re-docked on a table turns more about the vertical than it tilts), through
the rig's own touch model (`EyeSimEnv.touch_error`, the reading noise, the translation), and
calibrate's hold-out residual (`calibrate.holdout_residual`, `holdout_summary`) gives each
row's median and p95 as a fraction of the marker baseline, printed as the relative difference
from the paper's (Table II px / 398 px). docs/simulator.md quotes the result.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rcmact_cli.core.geometry import so3_exp  # noqa: E402
from rcmact_cli.sim.env import EnvConfig, EyeSimEnv  # noqa: E402
from rcmact_cli.stages import calibrate  # noqa: E402


def rows(env: EyeSimEnv, tilt_deg: float, yaw_deg: float, episodes: int, seed: int) -> dict:
    """calibrate's hold-out summary over `episodes` touch sets drawn with this rotation model."""
    ref, rig = env.g.fiducials(), env.rig
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(episodes):
        R = so3_exp(rng.normal(size=3) * np.radians([tilt_deg, tilt_deg, yaw_deg]))
        v = rng.normal(size=3)
        d = v / np.linalg.norm(v) * rig.rcm_translation_mm * rng.uniform(0.5, 1.0)

        def touch(k):
            p = ref[k]
            return R @ (p + env.touch_error(k, p, rng)) + d + rng.normal(size=3) * rig.fiducial_noise_mm

        meas = {k: touch(k) for k in ref}
        eps.append({"episode_id": str(i), "rows": 1,
                    "holdout": calibrate.holdout_residual(ref, meas, {3: touch(3)})})
    return calibrate.holdout_summary(eps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", nargs="+", default=["18,18", "12,24", "10,26", "8,27"],
                    help="TILT,YAW pairs: rotation-vector std about each horizontal axis and the vertical (deg).")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=11)
    a = ap.parse_args()
    env = EyeSimEnv(EnvConfig(render=False))  # the paper rig: its touch model and translation
    for pair in a.split:
        tilt, yaw = (float(x) for x in pair.split(","))
        r = rows(env, tilt, yaw, a.episodes, a.seed)
        print(json.dumps({"tilt_deg": tilt, "yaw_deg": yaw, **{
            f"fiducials_{n}": {"median": round(r[n]["median"], 3), "p95": round(r[n]["p95"], 3),
                               "vs_paper": [round(r[n]["median"] / r[n]["paper_median"] - 1, 3),
                                            round(r[n]["p95"] / r[n]["paper_p95"] - 1, 3)]}
            for n in ("1", "2", "3")}}))


if __name__ == "__main__":
    main()
