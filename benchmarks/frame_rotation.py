"""Does the robot/eye rotation still reach the policy? Per trial: its rotation, its aim.

    .venv/bin/python benchmarks/frame_rotation.py ROLLOUTS [ROLLOUTS ...] [--label NAME]

For every trial of the given `simulate rollout` folders: the angle of the true robot/eye
rotation at the trial's start (/truth/R, degrees), the closest the tip came to the black ring's
centre in x, y over the trial (mm, C0), whether it reached, and for a calibrated deployment
where the episode-start fit sends a target at the ring's centre (x, y and depth, mm in C0:
R0^T (R_fit p + d_fit - d0) - p). Prints the rank correlation
(Spearman) of angle and closest approach over all trials, and both halves split at the median
angle. A policy that cancels the frame error (RCM-ACT's calibrated frame, or a fully relative
action frame on a rig without tilts) shows no dependence; one that still sees it aims worse
the larger the rotation. docs/results.md quotes it for Table I's rows on the paper rig.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rcmact_cli.core import formats as F  # noqa: E402
from rcmact_cli.core.geometry import apply, apply_inverse  # noqa: E402


def rotation_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(float)


def trials(folder: Path) -> list[dict]:
    index = json.loads((folder / "rollouts.json").read_text())
    rows = []
    for t in index["trials"]:
        if not t.get("file"):
            continue  # a crashed trial has no file
        with h5py.File(folder / t["file"]) as f:
            tip = f[f"{F.TRUTH}/tip"][()]
            ring = f[f"{F.TRUTH}/rings/black/pos"][()]
            R0, d0 = f[f"{F.TRUTH}/R"][0], f[f"{F.TRUTH}/d"][0]
        fit, p = t.get("calibration"), ring[0]
        err = apply_inverse(R0, d0, apply(fit["R"], fit["d"], p)) - p if fit else None
        rows.append({"angle_deg": rotation_deg(R0),
                     "fit_error_xy_z_mm": None if err is None else (float(np.hypot(*err[:2])), float(abs(err[2]))),
                     "closest_mm": float(np.linalg.norm(tip[:, :2] - ring[:, :2], axis=1).min()),
                     "reached": bool(t["outcome"].get("reached", t["outcome"].get("grasped", False)))})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rollouts", type=Path, nargs="+")
    ap.add_argument("--label", default=None, help="Name printed with the figures.")
    a = ap.parse_args()
    rows = [r for folder in a.rollouts for r in trials(folder)]
    if len(rows) < 4:
        raise SystemExit(f"error: {len(rows)} trials with files; need at least 4")
    ang = np.array([r["angle_deg"] for r in rows])
    near = np.array([r["closest_mm"] for r in rows])
    rho = float(np.corrcoef(ranks(ang), ranks(near))[0, 1])
    low = ang < np.median(ang)
    print(json.dumps({"label": a.label or str(a.rollouts[0].parent), "trials": len(rows),
                      "angle_deg_median": round(float(np.median(ang)), 1),
                      "closest_mm_median": round(float(np.median(near)), 3),
                      "spearman_angle_closest": round(rho, 3),
                      "closest_mm_median_below_above_median_angle": [round(float(np.median(near[low])), 3),
                                                                     round(float(np.median(near[~low])), 3)],
                      "fit_error_at_ring_mm_median_xy_z": fit_median(rows)}))


def fit_median(rows: list[dict]) -> list[float] | None:
    errs = np.array([r["fit_error_xy_z_mm"] for r in rows if r["fit_error_xy_z_mm"] is not None])
    return [round(float(v), 3) for v in np.median(errs, axis=0)] if len(errs) else None


if __name__ == "__main__":
    main()
