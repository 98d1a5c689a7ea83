"""The failure classifier against the simulator's own cause: the table in docs/evaluation.md.

    MUJOCO_GL=egl .venv/bin/python benchmarks/failure_agreement.py [--seeds 1 2 3] [--out DIR]

Scripted trials with one deliberate error each (tests/failure_helpers.py: jaws closing 0.75
mm above the expert's grasp point, the tip 0.5 mm beside the ring centre across the closing
axis, a 15 deg roll error, and the expert plan unchanged), every seed without and with
mid-episode RCM drift, written as rollout files and labelled by `rcmact failure-classify`'s
stage. Prints the confusion table (rows: simulator true class, columns: label) and every
disagreement with its evidence summary.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from failure_helpers import (SMALL, phantom_of, write_rollouts_index,  # noqa: E402
                             write_scripted_rollout)
from rcmact_cli.sim.env import EyeSimEnv  # noqa: E402
from rcmact_cli.stages import failure_classify as FCS  # noqa: E402

MODES = ("above_rim", "misreach", "yaw", "success")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--out", type=Path, default=None, help="Keep the trials here (default: a temp dir).")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="failure_agreement_"))
    out.mkdir(parents=True, exist_ok=True)
    env = EyeSimEnv(SMALL)
    t0 = time.perf_counter()
    scripts = [(mode, seed, drift) for drift in (False, True) for mode in MODES for seed in args.seeds]
    rows = [write_scripted_rollout(env, out / f"trial_{k:03d}.h5", seed, mode, drift=drift, render=False)
            for k, (mode, seed, drift) in enumerate(scripts)]
    write_rollouts_index(out, rows, phantom_of(out / "trial_000.h5"))
    res = FCS.run(FCS.FailureConfig(rollouts=out))
    wall = time.perf_counter() - t0
    conf = res.confusion
    labels = conf["labels"]
    print(f"{len(rows)} scripted trials, seeds {args.seeds}, in {wall:.0f} s -> {out}")
    print("| true \\ label | " + " | ".join(FCS.SHORT[lab] for lab in labels) + " |")
    print("|---" * (len(labels) + 1) + "|")
    for lab, line in zip(labels, conf["matrix"]):
        print(f"| {FCS.SHORT[lab]} | " + " | ".join(str(v) for v in line) + " |")
    n_agree = sum(t["agree"] for t in res.trials)
    print(f"agreement {n_agree}/{len(res.trials)} ({conf['agreement']:.0%})")
    for t in res.trials:
        if not t["agree"]:
            mode, seed, drift = scripts[t["trial"]]
            print(f"  trial {t['trial']} ({mode}, seed {seed}, drift {drift}): true {t['true_cause']} -> "
                  f"{t['label']}: {t['summary']}")


if __name__ == "__main__":
    main()
