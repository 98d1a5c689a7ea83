"""How well the two microscope cameras locate a point: the bound on tracking the tip as a fiducial.

    .venv/bin/python benchmarks/stereo_depth.py [--sizes 128x96 640x480] [--px 1.0]

For a point near the grasp (C0 (0.5, 0.3, 0.3) mm) it takes the Jacobian of both cameras'
projections (PhantomGeometry.projection, the P written to every recording) and prints the
pixels per mm along x, y, z and the triangulated point's standard deviation per axis for a
detection error of --px pixels per image coordinate (linearised least squares). Online
re-calibration from the tip seen in both views can be no better than this per sample.
"""

from __future__ import annotations

import argparse

import numpy as np

from rcmact_cli.policy.recalibrate import project
from rcmact_cli.sim.scene import PhantomGeometry


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["128x96", "640x480"])
    ap.add_argument("--px", type=float, default=1.0, help="Detection error per image coordinate (px).")
    args = ap.parse_args()
    g, p = PhantomGeometry(), np.array([0.5, 0.3, 0.3])
    for size in args.sizes:
        w, h = (int(v) for v in size.split("x"))
        rows = []
        for cam in g.cameras:
            P = g.projection(cam, w, h)
            rows.append(np.stack([(project(P, p + e) - project(P, p - e)) / 2e-4
                                  for e in np.eye(3) * 1e-4], axis=1))  # (2, 3) px/mm
        J = np.vstack(rows)  # (4, 3)
        std = args.px * np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
        print(f"{size}: left camera px/mm x {J[0, 0]:.2f}, y {abs(J[1, 1]):.2f}; disparity px/mm of z "
              f"{J[0, 2] - J[2, 2]:.3f}; triangulated std for {args.px} px: x {std[0]:.3f}, y {std[1]:.3f}, "
              f"z {std[2]:.3f} mm")


if __name__ == "__main__":
    main()
