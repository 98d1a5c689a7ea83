"""How well the two microscope cameras locate a point: the bound on tracking the tip as a fiducial.

    .venv/bin/python benchmarks/stereo_depth.py [--sizes 128x96 640x480] [--px 1.0]

For a point near the grasp (C0 (0.5, 0.3, 0.3) mm) it takes the Jacobian of both cameras'
projections (PhantomGeometry.projection, the P written to every recording) and prints the
pixels per mm along x, y, z and the triangulated point's standard deviation per axis for a
detection error of --px pixels per image coordinate (linearised least squares, policy/recalibrate.triangulation_cov). Online
re-calibration from the tip seen in both views can be no better than this per sample.
"""

from __future__ import annotations

import argparse

import numpy as np

from rcmact_cli.policy.recalibrate import projection_jacobian, triangulation_cov
from rcmact_cli.sim.scene import PhantomGeometry


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["128x96", "640x480"])
    ap.add_argument("--px", type=float, default=1.0, help="Detection error per image coordinate (px).")
    args = ap.parse_args()
    g, p = PhantomGeometry(), np.array([0.5, 0.3, 0.3])
    for size in args.sizes:
        w, h = (int(v) for v in size.split("x"))
        Ps = [g.projection(cam, w, h) for cam in g.cameras]
        J = np.vstack([projection_jacobian(P, p) for P in Ps])  # (4, 3) px/mm
        std = np.sqrt(np.diag(triangulation_cov(Ps, p, args.px)))
        print(f"{size}: left camera px/mm x {J[0, 0]:.2f}, y {abs(J[1, 1]):.2f}; disparity px/mm of z "
              f"{J[0, 2] - J[2, 2]:.3f}; triangulated std for {args.px} px: x {std[0]:.3f}, y {std[1]:.3f}, "
              f"z {std[2]:.3f} mm")


if __name__ == "__main__":
    main()
