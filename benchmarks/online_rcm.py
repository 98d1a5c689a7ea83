"""Online re-calibration under --drift against the simulator's truth, with a stand-in or the real tip detector.

    MUJOCO_GL=egl .venv/bin/python benchmarks/online_rcm.py [--trials 10] [--px 0.1 0.3 1.0] [--size 128x96]
        [--fit anisotropic|isotropic] [--rig ideal|paper] [--prior-sigma 0.02] [--detector standin|grey]

The scripted expert plan (tests/safety_helpers.py) runs under drift, through the safety filter;
at every 15 Hz target a tip pair (kinematics, triangulated) goes to policy/recalibrate.OnlineFit,
whose estimate maps the filter's zones. The stand-in detector is the true tip projected through
each camera's P (as written to the recordings) plus N(0, px) pixel noise per coordinate, and 5%
of frames 10 px off (a mis-detection; --outliers): what a detector of a given accuracy would
buy. --detector grey renders both cameras at every target and runs the classical detector
(policy/tipdetect.py), hinted by the kinematics through the current estimate; the pair is then
the jaws' distal end, and --px is the pixel error its covariance assumes (--bias: a per-camera
offset taken off each detection). --detector runtime
is the rollout's own path (policy/online.OnlineRecalibration): every frame as the cameras
deliver it, after their latency, the views paired across their exposure times.
--fit anisotropic (the default) gives each pair the triangulation's covariance for --px, at
least 0.05 px (policy/recalibrate.triangulation_cov; the floor, 0.05 mm in depth, matches the
isotropic fit's); isotropic weights every axis alike by the depth error (sample_sigma_mm).
Printed per detector accuracy: the RMS over all targets of the tip-position error
|T^-1(p_robot) - p_C0,true| for the episode-start fit and the online fit (3-D, x-y and z), the
largest per-trial RMS, the trials with any retina contact and the full-task successes.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rcmact_cli.policy.recalibrate import (OnlineConfig, OnlineFit, project, triangulate,  # noqa: E402
                                           triangulation_cov)
from rcmact_cli.policy.online import OnlineRecalibration  # noqa: E402
from rcmact_cli.policy.safety import SafetyConfig  # noqa: E402
from rcmact_cli.policy.tipdetect import detect_tip, hint, jaw_end, shaft_axis  # noqa: E402
from rcmact_cli.core.geometry import calibrate_points  # noqa: E402
from tests.safety_helpers import scripted_trial  # noqa: E402


def tracker(px: float, size: tuple[int, int], rng: np.random.Generator, errors: dict[str, list[float]],
            outliers: float = 0.05, tau_s: float = 3.0, fit: str = "anisotropic", detector: str = "standin",
            prior_sigma_mm: float = 0.02, bias: np.ndarray = np.zeros((2, 2))):
    """The track(env, t) hook of scripted_trial: detect, triangulate, fit; log both fits' errors."""
    state: dict = {}

    def on_step(env, obs):
        if "online" in state and obs.new_frames:  # the frames as the cameras deliver them
            state["online"].observe(env.t, obs.qpos, {c: im for c, (_, im) in obs.new_frames.items()})

    def track(env, t):
        if detector == "runtime":
            if "online" not in state:
                state["start"] = start_fit(env)
                cfg = OnlineConfig(tau_s=tau_s, prior_sigma_mm=prior_sigma_mm, detector_px=px)
                state["online"] = OnlineRecalibration(
                    cfg, {c: env.g.projection(c, *size) for c in env.g.cameras}, env.rcm_robot,
                    env.g.pad_length / 2, state["start"], np.stack(list(env.g.fiducials().values())), env.t,
                    max(env.timing["latency_ms"].values()) / 1000.0, 1.5 / env.config.camera_hz)
            est = state["online"].update(env.t)
            log_errors(env, errors, state["start"], est)
            return est["R"], est["d"]
        if not state:
            state["start"] = start_fit(env)
            # weights as the per-sample error: depth dominates (benchmarks/stereo_depth.py, 2.1 mm per px)
            cfg = OnlineConfig(sample_sigma_mm=max(0.05, 2.1 * px * 128 / size[0]), tau_s=tau_s,
                               prior_sigma_mm=prior_sigma_mm)
            state["fit"] = OnlineFit(cfg, state["start"], np.stack(list(env.g.fiducials().values())), t)
            state["Ps"] = [env.g.projection(c, *size) for c in env.g.cameras]
        tip = env.tip_pose_c0()[0]
        robot = env.qpos_robot()[:3]
        if detector == "grey":
            images = env.render()
            R, d, _ = state["fit"].last
            axis = shaft_axis(robot, env.rcm_robot)
            robot = jaw_end(robot, env.rcm_robot, env.g.pad_length / 2)
            uvs = [detect_tip(images[c], *hint(P, R, d, robot, axis)) - b
                   for c, P, b in zip(env.g.cameras, state["Ps"], bias)]
        else:
            uvs = [project(P, tip) + rng.normal(size=2) * px + (rng.uniform(-10, 10, 2) if rng.random() < outliers else 0)
                   for P in state["Ps"]]
        p_c0 = triangulate(state["Ps"], uvs)
        cov = triangulation_cov(state["Ps"], p_c0, max(px, 0.05)) if fit == "anisotropic" and np.isfinite(p_c0).all() else None
        state["fit"].add(t, robot, p_c0, cov)
        est = state["fit"].estimate(t)
        log_errors(env, errors, state["start"], est)
        return est["R"], est["d"]

    return track, on_step


def start_fit(env) -> tuple[np.ndarray, np.ndarray]:
    """The episode-start fit of the touches to the phantom model's fiducials (the frame of P)."""
    fit0 = calibrate_points(env.g.fiducials(), {i: p for i, (p, _) in env.fiducials_measured.items()},
                            3, Path("online_rcm"))
    return fit0["R"], fit0["d"]


def log_errors(env, errors: dict[str, list], start, est) -> None:
    """Both fits' tip-position error now (C0 mm): where each maps the kinematic tip, less the truth."""
    tip, robot = env.tip_pose_c0()[0], env.qpos_robot()[:3]
    for name, (R, d) in (("start", start), ("online", (est["R"], est["d"]))):
        errors[name].append(R.T @ (robot - d) - tip)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--px", type=float, nargs="+", default=[0.1, 0.3, 1.0])
    ap.add_argument("--size", default="128x96", help="Image size the detector works at (WxH).")
    ap.add_argument("--tau", type=float, default=3.0, help="OnlineConfig.tau_s (s).")
    ap.add_argument("--outliers", type=float, default=0.05, help="Fraction of frames mis-detected by up to 10 px.")
    ap.add_argument("--rig", default="ideal", help="Rig profile (sim/rig.py): ideal (10 um touches, random-walk "
                                                  "drift) or paper (its touch error and creep).")
    ap.add_argument("--prior-sigma", type=float, default=0.02,
                    help="OnlineConfig.prior_sigma_mm: the start fit's error (mm; the paper rig's touches are coarser).")
    ap.add_argument("--detector", choices=("standin", "grey", "runtime"), default="standin",
                    help="The true tip plus noise, the classical detector on both views rendered at each "
                         "target, or the runtime's re-calibration (policy/online.py) fed every frame the "
                         "cameras deliver (latency, unsynchronised views; always anisotropic).")
    ap.add_argument("--bias", type=float, nargs=4, default=[0.0] * 4, metavar=("LU", "LV", "RU", "RV"),
                    help="--detector grey: a per-camera pixel bias (u, v of left, right) subtracted from each "
                         "detection, e.g. the mean errors benchmarks/tip_detector.py prints.")
    ap.add_argument("--fit", choices=("anisotropic", "isotropic"), default="anisotropic",
                    help="Weight pairs by the triangulation's covariance, or alike in every axis.")
    args = ap.parse_args()
    from rcmact_cli.sim.env import EnvConfig, EyeSimEnv
    from rcmact_cli.sim.rig import rig_profile

    size = tuple(int(v) for v in args.size.split("x"))
    env = EyeSimEnv(EnvConfig(render=args.detector != "standin", image_width=size[0], image_height=size[1],
                              rig=rig_profile(args.rig)))
    for px in args.px:
        rms = {"start": [], "online": []}
        every = {"start": [], "online": []}
        contacts = success = 0
        for s in range(args.trials):
            errors = {"start": [], "online": []}
            track, on_step = tracker(px, size, np.random.default_rng([s, 2]), errors, args.outliers, args.tau,
                                     args.fit, args.detector, args.prior_sigma,
                                     np.reshape(args.bias, (2, 2)))
            r = scripted_trial(env, 100 + s, safety=SafetyConfig(), drift=True, track=track,
                               on_step=on_step if args.detector == "runtime" else None)
            for k in rms:
                e = np.asarray(errors[k])  # (n, 3)
                rms[k].append(float(np.sqrt((e ** 2).sum(1).mean())))
                every[k].append(e)
            contacts += r["contact_steps"] > 0
            success += bool(r["outcome"]["success"])
        line = [f"{args.rig} rig, {args.size} {args.detector} detector {px} px, {args.fit} fit:"]
        for k in ("start", "online"):
            e = np.concatenate(every[k])
            line.append(f"{k} fit RMS {np.sqrt((e ** 2).sum(1).mean()):.3f} mm (xy {np.sqrt((e[:, :2] ** 2).sum(1).mean()):.3f}, "
                        f"z {np.sqrt((e[:, 2] ** 2).mean()):.3f}; worst trial {max(rms[k]):.3f});")
        line.append(f"retina contact trials {contacts}/{args.trials}, success {success}/{args.trials}")
        print(" ".join(line), flush=True)


if __name__ == "__main__":
    main()
