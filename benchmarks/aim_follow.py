"""How a policy's in-plane aim follows its x-y state input: the analysis behind docs/results.md,
session 10.

    .venv/bin/python benchmarks/aim_follow.py RUN [RUN ...]

For each held-out episode of the run's split, at the rows 15, 30 and 45 (0.5, 1.0 and 1.5 s at
30 Hz) before the expert's first closure, the chunk's commanded x, y at the expert's closure row
(absolute, C0) is predicted from the recorded frames with the recorded state, and with the
state's x (then y) moved by 0.2 mm, frames unchanged (`best.pt`, z = 0). The follow ratio is the
move of that point over 0.2 mm: 1 = the aim is an offset read from the images alone (where the
ring appears relative to the tip), 0 = an absolute point read from the images, the state
subtracted exactly. Also the mean distance of that point from the expert's grasp point.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import h5py
import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.policy.data import grasp_frame
from rcmact_cli.policy.runtime import Policy

BEFORE = (15, 30, 45)  # rows before the expert's closure
NUDGE_MM = 0.2


def follow(run: Path) -> dict[str, float]:
    cfg = json.loads((run / "config.json").read_text())
    pol = Policy.load(run / "checkpoints" / "best.pt")
    ratios, errors = [], []
    for path in cfg["split"]["test_paths"]:
        with h5py.File(path, "r") as f:
            q, a = f[F.S_QPOS][:], f[F.S_ACTION][:]
            g = grasp_frame(a[:, -1])
            for back in BEFORE:
                t = (g or 0) - back
                if g is None or t < 0 or back >= pol.chunk:
                    continue
                qs = np.repeat(q[t][None], 3, 0).astype(np.float64)  # recorded, x nudged, y nudged
                qs[1, 0] += NUDGE_MM
                qs[2, 1] += NUDGE_MM
                imgs = {c: np.repeat(f[F.image_key(c)][t][None], 3, 0) for c in pol.cameras}
                aim = pol.predict_chunk(qs, imgs)[:, back, :2]  # (3, 2) the commanded point at the closure row
                ratios.append([(aim[1, 0] - aim[0, 0]) / NUDGE_MM, (aim[2, 1] - aim[0, 1]) / NUDGE_MM])
                errors.append(float(np.linalg.norm(aim[0] - a[g, :2])))
    r = np.asarray(ratios)
    return {"n": len(r), "ratio_x": r[:, 0].mean(), "ratio_x_sd": r[:, 0].std(), "ratio_y": r[:, 1].mean(),
            "ratio_y_sd": r[:, 1].std(), "aim_error_mm": float(np.mean(errors))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    for run in ap.parse_args().runs:
        m = follow(run)
        print(f"{run}: follow ratio x {m['ratio_x']:.2f} (sd {m['ratio_x_sd']:.2f}), y {m['ratio_y']:.2f} "
              f"(sd {m['ratio_y_sd']:.2f}); held-out aim error {m['aim_error_mm']:.3f} mm (n {m['n']})")


if __name__ == "__main__":
    main()
