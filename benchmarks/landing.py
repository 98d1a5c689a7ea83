"""Where closed-loop grasps land: the analysis behind docs/results.md, session 5.

    MUJOCO_GL=egl .venv/bin/python benchmarks/landing.py ROLLOUTS [ROLLOUTS ...] [--trials]

For every trial file (rollouts or raw expert demos, both carry /truth) at the first row the
gripper command exceeds 0.5: the tip (`truth/tip`) against the black ring's nominal grasp
point (the rim point whose radial direction is across the shaft, sim/expert.py), split along
the approach (the line from the first recorded tip position to that point) and across it, in
C0 x and y, and radially and along the rim (tangential, positive counter-clockwise) at that
point. The expert's own demos give the baseline to compare with: even its landings are not
centred on the nominal point (docs/results.md, session 9).
With --trials, per trial: the outcome, the yaw at the first grasp (simulator verdict), the
landing azimuth and the commanded roll against the nominal ones (deg), the tip's distance
from the ring centre (mm).
"""

from __future__ import annotations

import argparse
import glob
import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import h5py  # noqa: E402
import numpy as np  # noqa: E402

from rcmact_cli.sim.env import EnvConfig, EyeSimEnv  # noqa: E402
from rcmact_cli.sim.expert import rim_grasp, wrap_angle as wrap_pi  # noqa: E402


def trial(env: EyeSimEnv, path: str) -> dict | None:
    with h5py.File(path) as h:
        cmd, tc, tt = h["command/q"][()], h["command/t_ns"][()], h["truth/t_ns"][()]
        shut = np.flatnonzero(cmd[:, 4] > 0.5)
        if not len(shut):
            return None
        i = min(int(np.searchsorted(tt, tc[shut[0]])), len(tt) - 1)
        bc, tip, tip0 = h["truth/rings/black/pos"][i], h["truth/tip"][i], h["truth/tip"][0]
        outcome = json.loads(h["truth"].attrs["outcome"])
        closes = [e for e in json.loads(h["truth"].attrs["events"]) if e["type"] == "close"]
        roll_cmd = float(cmd[shut[0], 3])
    nominal = np.arctan2(bc[1] - env.port[1], bc[0] - env.port[0]) + np.pi / 2
    G = bc[:2] + env.g.black.centre_radius * np.array([np.cos(nominal), np.sin(nominal)])
    u = (G - tip0[:2]) / np.linalg.norm(G - tip0[:2])
    e = tip[:2] - G
    phi = np.arctan2(tip[1] - bc[1], tip[0] - bc[0])
    _, th_nom = rim_grasp(env, bc, nominal, tip[2])
    jaw = lambda x: float(np.degrees((x + np.pi / 2) % np.pi - np.pi / 2))  # noqa: E731 (jaws: period pi)
    radial = np.array([np.cos(nominal), np.sin(nominal)])
    return {"file": os.path.basename(path), "cause": outcome["cause"], "along_mm": float(e @ u),
            "across_mm": float(e @ np.array([-u[1], u[0]])), "x_mm": float(e[0]), "y_mm": float(e[1]),
            "radial_mm": float(e @ radial), "tangential_mm": float(e @ np.array([-radial[1], radial[0]])),
            "yaw_deg": closes[0].get("yaw_deg") if closes else None,
            "azimuth_vs_nominal_deg": float(np.degrees(wrap_pi(phi - nominal))),
            "roll_vs_nominal_deg": jaw(roll_cmd - th_nom),
            "centre_distance_mm": float(np.hypot(*(tip[:2] - bc[:2])))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--trials", action="store_true", help="also print every trial")
    args = ap.parse_args()
    env = EyeSimEnv(EnvConfig(render=False))
    for d in args.dirs:
        rows = [r for f in sorted(glob.glob(os.path.join(d, "*.h5"))) if (r := trial(env, f))]
        if not rows:
            print(f"{d}: no trial closed the gripper")
            continue
        keys = (("along the approach", "along_mm"), ("across", "across_mm"), ("C0 x", "x_mm"), ("y", "y_mm"),
                ("radial", "radial_mm"), ("tangential", "tangential_mm"))
        a = np.array([[r[k] for _, k in keys] for r in rows])
        parts = ", ".join(f"{name} {m:+.3f} (sd {sd:.3f})" for (name, _), m, sd in zip(keys, a.mean(0), a.std(0)))
        print(f"{d}: {len(rows)} closures; mm: {parts}")
        if args.trials:
            for r in rows:
                yaw = "-" if r["yaw_deg"] is None else f"{r['yaw_deg']:.1f}"
                print(f"  {r['file']} {r['cause']:<22} yaw {yaw:>5}  azimuth {r['azimuth_vs_nominal_deg']:+6.1f}  "
                      f"roll {r['roll_vs_nominal_deg']:+6.1f}  r {r['centre_distance_mm']:.3f}")


if __name__ == "__main__":
    main()
