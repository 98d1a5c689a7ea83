"""Pixel error of the classical tip detector (policy/tipdetect.py) on rendered episodes.

    MUJOCO_GL=egl .venv/bin/python benchmarks/tip_detector.py [--episodes 3] [--rig paper] [--size 128x96] [--jpeg 90]

The scripted expert (tests/failure_helpers.py, mode "success"), as `simulate demos` drives it,
runs scenes seeded 2000.., rendered every --every control steps and passed through the
recordings' JPEG encoder (--jpeg quality; 0 = raw frames). The detector gets each camera's image and the hint a
rig would have: the kinematics mapped with the episode-start fit of the fiducial touches
through the camera's P. Its answer is compared with the truth, the jaws' distal end projected
through P. The detector learns nothing, so every frame is held out. Printed per camera: frames,
found, mean and std of the error (px, u and v), the RMS and the 90th and 99th percentile of
|error|.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rcmact_cli.core.geometry import calibrate_points  # noqa: E402
from rcmact_cli.core.images import decode, encode_jpeg  # noqa: E402
from rcmact_cli.policy.recalibrate import project  # noqa: E402
from rcmact_cli.policy.tipdetect import DetectorConfig, detect_tip, hint, jaw_end, shaft_axis  # noqa: E402
from tests.failure_helpers import scripted_targets  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--rig", default="paper")
    ap.add_argument("--size", default="128x96", help="Rendered WxH.")
    ap.add_argument("--spread-max", type=int, default=DetectorConfig.spread_max, help="DetectorConfig.spread_max.")
    ap.add_argument("--value-min", type=int, default=DetectorConfig.value_min, help="DetectorConfig.value_min.")
    ap.add_argument("--jpeg", type=int, default=90, help="JPEG quality the frames pass through (0: raw).")
    ap.add_argument("--every", type=int, default=4, help="Render every this many 60 Hz steps.")
    args = ap.parse_args()
    from rcmact_cli.sim.env import EnvConfig, EyeSimEnv
    from rcmact_cli.sim.rig import rig_profile

    w, h = (int(v) for v in args.size.split("x"))
    env = EyeSimEnv(EnvConfig(image_width=w, image_height=h, rig=rig_profile(args.rig)))
    half = env.g.pad_length / 2
    detector = DetectorConfig(spread_max=args.spread_max, value_min=args.value_min)
    errors: dict[str, list[np.ndarray]] = {c: [] for c in env.g.cameras}
    for ep in range(args.episodes):
        rng = np.random.default_rng([2000 + ep, 0])
        env.reset(rng)
        fids = env.touch_fiducials(rng)
        fit = calibrate_points(env.g.fiducials(), {i: p for i, (p, _) in fids.items()}, 3, Path(f"episode {ep}"))
        Ps = {c: env.g.projection(c, w, h) for c in env.g.cameras}
        traj = scripted_targets(env, rng, "success")
        traj[:, :3] = traj[:, :3] @ env.R0.T + env.d0
        for k, target in enumerate(traj):
            env.step(target, render=False)
            if k % args.every:
                continue
            images = {c: decode(encode_jpeg(im, args.jpeg)) if args.jpeg else im for c, im in env.render().items()}
            tip, frame = env.tip_pose_c0()
            truth = tip + frame[:, 2] * half
            tip_robot = env.qpos_robot()[:3]
            end = jaw_end(tip_robot, env.rcm_robot, half)
            for cam, im in images.items():
                uv, a = hint(Ps[cam], fit["R"], fit["d"], end, shaft_axis(tip_robot, env.rcm_robot))
                errors[cam].append(detect_tip(im, uv, a, detector) - project(Ps[cam], truth))
    for cam, e in errors.items():
        e = np.asarray(e)  # (n, 2) px
        ok = np.isfinite(e).all(1)
        r = np.linalg.norm(e[ok], axis=1)
        print(f"{args.rig} rig {args.size} jpeg {args.jpeg} spread <= {args.spread_max} value >= {args.value_min} {cam}: {ok.sum()}/{len(e)} found; error mean u {e[ok, 0].mean():+.2f} "
              f"v {e[ok, 1].mean():+.2f}, std u {e[ok, 0].std():.2f} v {e[ok, 1].std():.2f} px; RMS "
              f"{np.sqrt((r ** 2).mean()):.2f}, p90 {np.percentile(r, 90):.2f}, p99 {np.percentile(r, 99):.2f} px")


if __name__ == "__main__":
    main()
