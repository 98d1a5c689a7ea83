"""Retina contacts with and without the safety filter: the numbers in docs/safety.md.

    MUJOCO_GL=egl .venv/bin/python benchmarks/safety_contacts.py scripted [--rig paper|ideal] [--trials 100] [--baseline-trials 30] [--out FILE.json]
    MUJOCO_GL=egl .venv/bin/python benchmarks/safety_contacts.py rollout RUN [--rig paper|ideal] [--trials 20] [--time-limit 10]
    .venv/bin/python benchmarks/safety_contacts.py margin [--draws 5000]

`margin`: the episode-start fit's z error over the floor's work area (x +-4, y +-3 mm) for three
fiducial touches with 10 um noise under random offsets (the simulator's: 3 deg, ~1 mm), the
error the floor margin must cover.

`scripted`: the expert's plan sent as a 15 Hz policy (tests/safety_helpers.py: scripted_trial,
physics only), as it is (good) and made bad (targets pushed 1 mm toward the retina, or 0.5 mm
noise on x, y, z), each without and with the filter (the good plan also with its zones mapped by
the true transform, and by the true transform on the episode's own retina instead of the phantom
model's: the zones' errors taken out one by one); then under --drift with the filter's zones
mapped by the episode-start fit, by the true transform (what online re-calibration would
give at best), and by the start fit with a floor margin growing as 2 sigma of the drift.
`rollout`: a trained run deployed by `rollout.run` (rendered, the real runtime), its targets made
bad in process, without and with the filter.
Each row: trials, full-task successes, trials with any retina contact, least true clearance,
interventions per trial. Seeds 100.. (scripted) and the rollout stage's default 1000.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rcmact_cli.policy.safety import SafetyConfig  # noqa: E402
from tests.safety_helpers import perturb, scripted_trial  # noqa: E402


def summary(name: str, rows: list[dict], seconds: float) -> dict:
    clear = [r["min_clearance_mm"] for r in rows if r["min_clearance_mm"] is not None]
    iv = [r["interventions"] for r in rows if r["interventions"] is not None]
    return {"condition": name, "trials": len(rows), "success": sum(bool(r["success"]) for r in rows),
            "retina_contact_trials": sum(r["contact_steps"] > 0 for r in rows),
            "min_clearance_mm": min(clear) if clear else None,
            "median_min_clearance_mm": float(np.median(clear)) if clear else None,
            "interventions_per_trial": float(np.mean(iv)) if iv else None, "seconds": round(seconds, 1)}


def scripted(args) -> list[dict]:
    from rcmact_cli.sim.env import EnvConfig, EyeSimEnv
    from rcmact_cli.sim.rig import rig_profile

    env = EyeSimEnv(EnvConfig(render=False, rig=rig_profile(args.rig)))
    on = SafetyConfig()
    n, m = args.trials, args.baseline_trials  # the bad policy through the filter gets n, the rest m
    truth = lambda env, t: (env.R, env.d)  # noqa: E731
    conditions = [("good, off", None, None, False, False, m), ("good, on", None, on, False, False, m),
                  ("good, on (true transform)", None, on, False, True, m),
                  ("good, on (true transform and retina)", None, on, False, "retina", m),
                  ("retina 1 mm, off", "retina", None, False, False, m),
                  ("retina 1 mm, on", "retina", on, False, False, n),
                  ("noise 0.5 mm, off", "noise", None, False, False, m),
                  ("noise 0.5 mm, on", "noise", on, False, False, n),
                  ("good, drift, off", None, None, True, False, m),
                  ("good, drift, on (start fit)", None, on, True, False, m),
                  ("good, drift, on (true transform)", None, on, True, True, m),
                  ("good, drift, on (start fit, margin +0.12 mm/sqrt(s))", None,
                   dataclasses.replace(on, margin_growth_mm_per_sqrt_s=0.12), True, False, m)]
    if args.only:
        conditions = [c for c in conditions if args.only in c[0]]
    out = []
    for name, bad, safety, drift, oracle, trials in conditions:
        t = time.time()
        rows = []
        for s in range(trials):
            r = scripted_trial(env, 100 + s, bad=bad, safety=safety, drift=drift, track=truth if oracle else None,
                               sensed_retina=oracle == "retina")
            rows.append({**r, "success": r["outcome"]["success"]})
        out.append(summary(name, rows, time.time() - t))
        print(json.dumps(out[-1]), flush=True)
    return out


def rollout(args) -> list[dict]:
    from rcmact_cli.policy.runtime import RUNTIMES, Policy
    from rcmact_cli.stages import evaluate, rollout as R

    good = Policy.act
    out = []
    for bad in ("retina", "noise"):
        for on in (False, True):
            if args.only and args.only not in f"{bad}, {'on' if on else 'off'}":
                continue
            rng = np.random.default_rng(0)
            Policy.act = lambda self, o, t=None: perturb(good(self, o, t), self.R, bad, rng)  # noqa: E731
            t = time.time()
            with tempfile.TemporaryDirectory() as tmp:
                runtime = dataclasses.replace(RUNTIMES[args.runtime], safety=on)
                res = R.run(R.RolloutConfig(run=args.run, out=Path(tmp), trials=args.trials, runtime=runtime,
                                            time_limit_s=args.time_limit, image_size=args.image_size,
                                            rig=args.rig))
                rows = []
                for tr in res.trials:
                    if tr["crashed"]:
                        raise SystemExit(f"trial {tr['trial']} crashed: {tr['reason']}")
                    sc = evaluate.score_trial(Path(tmp) / tr["file"])
                    rows.append({"success": sc["success"], "contact_steps": sc["retina_contact_steps"],
                                 "min_clearance_mm": sc["min_clearance_mm"], "interventions": sc["interventions"]})
            out.append(summary(f"{bad}, {'on' if on else 'off'}", rows, time.time() - t))
            print(json.dumps(out[-1]), flush=True)
    Policy.act = good
    return out


def margin(args) -> list[dict]:
    from rcmact_cli.core import geometry as G
    from rcmact_cli.sim.scene import PhantomGeometry

    fid = np.stack(list(PhantomGeometry().fiducials().values()))  # (3, 3) C0
    floor = np.array([[x, y, 0.0] for x in np.linspace(-4, 4, 9) for y in np.linspace(-3, 3, 7)])
    rng = np.random.default_rng(0)
    worst = []
    for _ in range(args.draws):
        R, d = G.random_rotation(rng, 3.0), rng.normal(size=3)
        Rf, df = G.kabsch(fid, fid @ R.T + d + rng.normal(size=fid.shape) * 0.01)
        seen = (floor @ R.T + d - df) @ Rf  # where the fit puts the true floor points
        worst.append(np.abs(seen[:, 2]).max())
    row = {"condition": "start fit z error over the floor (max per draw)", "draws": args.draws,
           **{f"p{q}_mm": float(np.percentile(worst, q)) for q in (50, 99, 99.9)}, "max_mm": float(max(worst))}
    print(json.dumps(row))
    return [row]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    a = sub.add_parser("scripted")
    a.add_argument("--trials", type=int, default=100, help="Trials of the bad policies through the filter.")
    a.add_argument("--baseline-trials", type=int, default=30, help="Trials of every other condition.")
    b = sub.add_parser("rollout")
    b.add_argument("run", type=Path)
    b.add_argument("--trials", type=int, default=20)
    b.add_argument("--time-limit", type=float, default=10.0)
    b.add_argument("--runtime", default="rcmact", help="The runtime preset the policy is deployed with.")
    b.add_argument("--image-size", type=lambda s: tuple(int(v) for v in s.split("x")), default=None)
    c = sub.add_parser("margin")
    c.add_argument("--draws", type=int, default=5000)
    for p in (a, b):
        p.add_argument("--only", default=None, help="Run only the conditions whose name contains this.")
        p.add_argument("--rig", default="paper", help="The simulator's rig profile (paper, ideal).")
    for p in (a, b, c):
        p.add_argument("--out", type=Path, default=None, help="Also write the rows as JSON here.")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    rows = {"scripted": scripted, "rollout": rollout, "margin": margin}[args.mode](args)
    if args.out:
        args.out.write_text(json.dumps({"benchmark": "safety_contacts", "mode": args.mode,
                                        "args": {k: str(v) for k, v in vars(args).items()}, "rows": rows},
                                       indent=1))


if __name__ == "__main__":
    main()
