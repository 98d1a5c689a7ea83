"""Failure classification: label every failed closed-loop trial from its recorded data (paper Sec. IV-B).

The paper groups RCM-ACT's 9 failures of 20 into three modes, by frame-level inspection:
  grasp_slippage    the gripper closed 0.4-1.1 mm above the ring rim under a near-vertical approach
  lateral_misreach  the tip within 0.3-0.8 mm of the ring centre, but the jaws outside the annulus
                    (coinciding with mid-episode RCM drift > 0.2 mm)
  post_grasp_drop   the ring lost after a grasp with grip orientation off by more than 10 deg
and everything else is `other`, with what was seen. Here the same judgement is made from
what a trial file records, never from the simulator's own verdict:

  * the tip, per proprioception sample, moved into C0 with the recorded robot/eye transform
    (/truth R, d per step; without /truth, the episode-start calibration);
  * the tip frame (closing axis c, pad-width axis w, shaft axis s) from the RCM kinematics:
    the shaft pivots about the robot's registered RCM, rolled by theta;
  * the black ring's pose from /truth/rings/black (on the rig: the stereo tracker);
  * closures: the gripper reading reaches the level at which the jaw gap equals the wire
    diameter, 1 - wire / jaw_opening (about 0.67 on the simulated instrument).

Definitions (defaults are the paper's numbers; docs/evaluation.md):
  height above the rim  tip height over the top of the wire, along the ring normal (mm)
  slippage              also needs the pads clear of the wire along the shaft, |e_s| > pad_length / 2
  near-vertical         the tip's displacement over its last `approach_mm` before closure is
                        within `vertical_deg` of straight down (the shaft itself is ~33 deg off
                        vertical through the scleral port, so "vertical" is the approach path)
  in-plane distance     tip to ring centre, in the ring plane
  jaws outside          the nearest wire point is not between the pads: |e_c| > h_open - r_wire
                        (across the closing axis) or |e_w| > pad_width / 2 + r_wire; a mis-reach
                        also needs the wire level with the pads, |e_s| <= pad_length / 2
                        (e = wire point - tip in the tip frame; h_open = jaw half gap at closing)
  lifted / lost         the ring rose `lift_mm` above its rest height with the gripper closed,
                        then moved `lost_mm` away from the jaws before they opened
  grip orientation      in-plane angle between the closing axis and the rim's radial direction

Then, since the simulator knows the true cause (/truth outcome), the labels are compared
with it as a confusion table; see TRUE_CLASS for the mapping of simulator causes to modes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from rcmact_cli import __version__
from rcmact_cli.core import formats as F
from rcmact_cli.core import folders as FD
from rcmact_cli.core import geometry as G
from rcmact_cli.core import runs as RN
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default, to_jsonable
from rcmact_cli.core.errors import ConfigError, InputError

STAGE = "failure-classify"
SUCCESS, SLIPPAGE, MISREACH, DROP, OTHER = ("success", "grasp_slippage", "lateral_misreach",
                                            "post_grasp_drop", "other")
LABELS = (SUCCESS, SLIPPAGE, MISREACH, DROP, OTHER)
SHORT = {SUCCESS: "success", SLIPPAGE: "slippage", MISREACH: "mis-reach", DROP: "drop", OTHER: "other"}
# The simulator's outcome causes (sim/grasp.py task_outcome) as the paper's modes: closing on
# air above the wire is what the paper sees as slippage off the rim; a pad on or beside the
# wire is the lateral mis-reach; a lifted ring slipping from an insecure grip is the drop.
TRUE_CLASS = {"success": SUCCESS, "no_grasp:above_rim": SLIPPAGE, "no_grasp:missed_wire": MISREACH,
              "no_grasp:clipped_rim": MISREACH, "slipped": DROP}
CLOSED_TOL = 1e-3  # gripper reading tolerance at the wire-closure level


@dataclass(frozen=True)
class FailureConfig:
    """Options of `rcmact failure-classify`; thresholds default to the paper's numbers."""

    rollouts: Path = doc(help="Rollout directory: trial_XXX.h5 files and rollouts.json.")
    out: Optional[Path] = doc(None, help="Output JSON (default ROLLOUTS/failures.json).")
    slip_min_mm: float = doc(0.4, help="Grasp slippage: least closure height above the rim (mm).")
    slip_max_mm: float = doc(1.1, help="Grasp slippage: greatest closure height above the rim (mm).")
    vertical_deg: float = doc(20.0, help="Near-vertical approach: the last approach path within this of straight down (deg).")
    approach_mm: float = doc(1.0, help="Length of the approach path measured before closure (mm).")
    misreach_min_mm: float = doc(0.3, help="Lateral mis-reach: least in-plane tip distance from the ring centre (mm).")
    misreach_max_mm: float = doc(0.8, help="Lateral mis-reach: greatest in-plane tip distance from the ring centre (mm).")
    drift_mm: float = doc(0.2, help="Mid-episode RCM drift worth noting with a mis-reach (mm).")
    drop_yaw_deg: float = doc(10.0, help="Post-grasp drop: grip orientation error beyond this (deg).")
    lift_mm: float = doc(0.2, help="A ring counts as lifted this far above its rest height (mm).")
    lost_mm: float = doc(0.3, help="A lifted ring counts as lost when it moves this far from the jaws while closed (mm).")

    def __post_init__(self) -> None:
        for name in ("slip_min_mm", "misreach_min_mm", "vertical_deg", "approach_mm", "drift_mm",
                     "drop_yaw_deg", "lift_mm", "lost_mm"):
            if getattr(self, name) < 0 or not np.isfinite(getattr(self, name)):
                raise ConfigError(name, getattr(self, name), "must be a finite number >= 0")
        if self.slip_max_mm < self.slip_min_mm:
            raise ConfigError("slip_max_mm", self.slip_max_mm, "must be >= --slip-min-mm")
        if self.misreach_max_mm < self.misreach_min_mm:
            raise ConfigError("misreach_max_mm", self.misreach_max_mm, "must be >= --misreach-min-mm")

    @property
    def out_path(self) -> Path:
        return self.out if self.out is not None else self.rollouts / RN.FAILURES_FILE


@dataclass
class FailureResult:
    out: Path
    rollouts: Path
    n_trials: int
    n_success: int
    n_failed: int
    counts: dict[str, int]  # classifier label -> trials (successes included)
    confusion: dict[str, Any]  # labels, matrix [true][predicted], agreement
    trials: list[dict[str, Any]] = field(default_factory=list)


# --- the simulated phantom's geometry --------------------------------------------------
def known_phantom():
    """(geometry, phantom_id) of the simulated eye phantom, the one this classifier can measure."""
    from rcmact_cli.sim.recorder import phantom_geometry_dict
    from rcmact_cli.sim.scene import PhantomGeometry

    g = PhantomGeometry()
    return g, F.phantom_id(phantom_geometry_dict(g))


# --- reading one trial -------------------------------------------------------------------
def read_trial(path: Path) -> dict[str, Any]:
    """Proprio, the per-step transform and ring poses of one rollout file (C0 where noted)."""
    from rcmact_cli.sim.recorder import read_truth

    with F.open_h5(path, [F.RAW_FORMAT]) as f:
        for key in (f"{F.PROPRIO}/{F.T_NS}", f"{F.PROPRIO}/{F.Q}"):
            if key not in f:
                raise InputError("missing dataset", path, "/" + key)
        if F.TRUTH not in f:
            raise InputError("no /truth group: ring poses are needed (a simulated rollout)", path,
                             "/" + F.TRUTH)
        phantom = F.attr_str(f[F.PHANTOM].attrs.get("phantom_id", "")) if F.PHANTOM in f else ""
        out = {"t_ns": f[f"{F.PROPRIO}/{F.T_NS}"][()], "q": f[f"{F.PROPRIO}/{F.Q}"][()],
               "truth": read_truth(f), "phantom_id": phantom or None,
               "fiducials": {}, "fiducials_ref": None}
        if F.FID_IDS in f and F.FID_P in f:
            out["fiducials"] = {int(i): p for i, p in zip(f[F.FID_IDS][()], f[F.FID_P][()])}
            if F.PHANTOM_REF in f:
                out["fiducials_ref"] = f[F.PHANTOM_REF][()]
    tr = out["truth"]
    for key in ("t_ns", "R", "d", "rings/black/pos", "rings/black/quat", "rings/orange/pos"):
        if key not in tr:
            raise InputError("missing dataset", path, f"/{F.TRUTH}/{key}")
    q = out["q"]
    if q.ndim != 2 or q.shape[1] != F.Q_DIM or len(q) != len(out["t_ns"]) or len(q) < 1:
        raise InputError(f"expected (N, {F.Q_DIM}) with N = len(t_ns) >= 1, got {q.shape}", path,
                         f"/{F.PROPRIO}/{F.Q}")
    return out


def calibration_of(trial: dict[str, Any]) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """The episode-start (R, d) the policy used: recorded by the rollout, else refit from the touches."""
    cal = trial["truth"].get("calibration")
    if isinstance(cal, dict) and "R" in cal and "d" in cal:
        return np.asarray(cal["R"], float), np.asarray(cal["d"], float)
    ref, fids = trial["fiducials_ref"], trial["fiducials"]
    if ref is None or len(fids) < 3 or len(ref) != len(fids):
        return None
    ids = sorted(fids)
    try:
        return G.fit_rigid(np.asarray(ref, float), np.stack([fids[i] for i in ids]))
    except Exception:  # noqa: BLE001 - degenerate touches: no calibration to report
        return None


# --- per-closure evidence ----------------------------------------------------------------
def _tip_frame(g, R0, d0, R_t, d_t, p_robot, theta):
    """Tip position and frame (c, w, s) in C0 at one sample, through the robot's registered RCM."""
    from rcmact_cli.sim.controller import rcm_fk, rcm_ik

    rcm_robot, Rrcm_robot = R0 @ g.port + d0, R0 @ g.rcm_rotation()
    o, Rr = R_t.T @ (rcm_robot - d_t), R_t.T @ Rrcm_robot
    p = R_t.T @ (p_robot - d_t)
    pitch, yaw, depth = rcm_ik(o, Rr, p)
    return rcm_fk(o, Rr, pitch, yaw, depth, theta)


def reading_at_last_opening(grip: np.ndarray) -> float:
    """Gripper reading where the jaws last opened before a closure (grip: readings up to it).

    The jaws close from there: a pause is not an opening, so the closure's gap is the one
    after the last sample whose reading fell (the simulator's rule, sim/env.py), or the
    first reading when the jaws never opened in the window.
    """
    fell = np.flatnonzero(np.diff(grip) < 0)
    return float(grip[fell[-1] + 1] if len(fell) else grip[0])


def closure_evidence(cfg: FailureConfig, g, trial: dict[str, Any], k: int, tips: np.ndarray,
                     ti: np.ndarray, g_open: float, opened_at: int) -> dict[str, Any]:
    """Every figure the modes are judged on, for the closure at proprio sample k."""
    from rcmact_cli.sim.grasp import nearest_rim_point, quat_to_mat

    tr = trial["truth"]
    j = ti[k]
    R0, d0 = np.asarray(tr["R0"], float), np.asarray(tr["d0"], float)
    tip, frame = _tip_frame(g, R0, d0, tr["R"][j], tr["d"][j], trial["q"][k, :3], trial["q"][k, 3])
    c, w, s = frame[:, 0], frame[:, 1], frame[:, 2]
    ring = g.black
    pos, Rring = tr["rings/black/pos"][j], quat_to_mat(tr["rings/black/quat"][j])
    n = Rring[:, 2]
    rel = tip - pos
    r_w = ring.wire_diameter / 2
    height = float(rel @ n - r_w)  # over the top of the wire
    rho = float(np.linalg.norm(rel - (rel @ n) * n))
    P, radial, _ = nearest_rim_point(ring, pos, Rring, tip)
    e = P - tip
    e_c, e_w, e_s = float(e @ c), float(e @ w), float(e @ s)
    h_open = g.jaw_opening / 2 * (1.0 - g_open)
    between = abs(e_c) <= h_open - r_w and abs(e_w) <= g.pad_width / 2 + r_w
    c_p = c - (c @ n) * n
    yaw = float(np.degrees(np.arccos(min(1.0, abs(c_p @ radial) / max(np.linalg.norm(c_p), 1e-12)))))
    # Approach: displacement over the last approach_mm of travel before the closure.
    back = k
    while back > 0 and np.linalg.norm(tips[k] - tips[back]) < cfg.approach_mm:
        back -= 1
    v = tips[k] - tips[back]
    approach = (float(np.degrees(np.arccos(np.clip(-(v @ n) / np.linalg.norm(v), -1, 1))))
                if np.linalg.norm(v) > 1e-6 else None)
    # After the closure, until the jaws open again: did the ring rise with them, then leave them?
    rng_ = slice(k, opened_at)
    zs = (tr["rings/black/pos"][ti[rng_]] - pos) @ n  # (m,) ring rise above rest
    sep = np.linalg.norm(tr["rings/black/pos"][ti[rng_]] - tips[rng_], axis=1)  # (m,)
    lift = float(zs.max()) if len(zs) else 0.0
    lifted = lift >= cfg.lift_mm
    lost = False
    if lifted:
        first = int(np.argmax(zs >= cfg.lift_mm))
        lost = bool((sep[first:] - sep[0]).max() > cfg.lost_mm)
    d_traj = np.linalg.norm(tr["d"][: j + 1] - d0, axis=1)  # (j,) RCM translation drift so far
    cal = calibration_of(trial)
    frame_err = None
    if cal is not None:
        believed = G.apply_inverse(cal[0], cal[1], trial["q"][k, :3])
        frame_err = float(np.linalg.norm(believed - tip))
    return {"sample": int(k), "t_s": float((trial["t_ns"][k] - trial["t_ns"][0]) / 1e9),
            "height_above_rim_mm": height, "in_plane_from_centre_mm": rho,
            "approach_from_vertical_deg": approach, "jaws_outside_annulus": not between,
            "e_c_mm": e_c, "e_w_mm": e_w, "e_s_mm": e_s, "h_open_mm": float(h_open),
            "grip_yaw_deg": yaw, "lift_mm": lift, "lifted": bool(lifted), "lost_before_open": lost,
            "released": bool(opened_at < len(trial["q"])),
            "drift_at_closure_mm": float(d_traj[-1]), "drift_max_mm": float(d_traj.max()),
            "drift_exceeded": bool(d_traj[-1] > cfg.drift_mm),
            "frame_error_at_closure_mm": frame_err}


def classify_trial(cfg: FailureConfig, g, trial: dict[str, Any]) -> dict[str, Any]:
    """Label, evidence and a one-line summary of one recorded trial."""
    from rcmact_cli.sim.grasp import placement, retina_from_truth

    tr = trial["truth"]
    t_ns, q = trial["t_ns"], trial["q"]
    ti = np.clip(np.searchsorted(tr["t_ns"], t_ns), 0, len(tr["t_ns"]) - 1)  # (N,) truth row per sample
    Rt, dt = tr["R"][ti], tr["d"][ti]
    tips = np.einsum("nji,nj->ni", Rt, q[:, :3] - dt)  # (N, 3) tip in C0: R^T (p - d)
    g_close = 1.0 - g.black.wire_diameter / g.jaw_opening
    closed = q[:, 4] >= g_close - CLOSED_TOL  # (N,)
    starts = [int(k) for k in np.flatnonzero(closed[1:] & ~closed[:-1]) + 1]
    if closed[0]:
        starts.insert(0, 0)
    closures = []
    for n_, k in enumerate(starts):
        prev = starts[n_ - 1] if n_ else 0
        opens = np.flatnonzero(~closed[k:])
        opened_at = k + int(opens[0]) if len(opens) else len(q)
        closures.append(closure_evidence(cfg, g, trial, k, tips, ti,
                                         reading_at_last_opening(q[prev:k + 1, 4]), opened_at))
    bp, bq, op = tr["rings/black/pos"][-1], tr["rings/black/quat"][-1], tr["rings/orange/pos"][-1]
    pl = placement(g, bp, bq, op, retina_from_truth(tr))
    d0 = np.asarray(tr["d0"], float)
    drift = float(np.linalg.norm(tr["d"] - d0, axis=1).max())
    ev: dict[str, Any] = {"closures": closures, "placement": pl, "drift_max_mm": drift,
                          "gripper_open_at_end": bool(not closed[-1]),
                          "duration_s": float((t_ns[-1] - t_ns[0]) / 1e9),
                          "closest_tip_to_ring_mm": float(np.linalg.norm(
                              tips - tr["rings/black/pos"][ti], axis=1).min())}
    held = [c for c in closures if c["lifted"]]
    # Still holding at the end: the jaws shut to the end on the ring, as the last closure either
    # lifted it or closed with the wire between the pads. Jaws closed again on nothing after the
    # release hold nothing (the simulator's rule is the ring's state, not the gripper's).
    last = closures[-1] if closures else None
    holding = bool(closed[-1] and last is not None and (
        last["lifted"] or (not last["jaws_outside_annulus"] and abs(last["e_s_mm"]) <= g.pad_length / 2)))
    ev["holding_at_end"] = holding
    if held and pl["inside"] and pl["resting"] and not holding:
        return {"label": SUCCESS, "evidence": ev,
                "summary": f"ring placed {pl['centre_distance_mm']:.2f} mm from the orange centre"}
    if not closures:
        return {"label": OTHER, "evidence": ev, "summary": (
            f"never closed the gripper in {ev['duration_s']:.1f} s (timed out; closest tip to the "
            f"ring {ev['closest_tip_to_ring_mm']:.2f} mm)")}
    if held:
        c = held[-1]
        if c["lost_before_open"]:
            if c["grip_yaw_deg"] > cfg.drop_yaw_deg:
                return {"label": DROP, "evidence": ev, "summary": (
                    f"ring lifted {c['lift_mm']:.2f} mm then lost; grip orientation off by "
                    f"{c['grip_yaw_deg']:.1f} deg")}
            return {"label": OTHER, "evidence": ev, "summary": (
                f"ring lost after a {c['lift_mm']:.2f} mm lift with the grip only "
                f"{c['grip_yaw_deg']:.1f} deg off")}
        if holding:
            what = "still holding the ring at the end"
        elif not pl["inside"]:
            what = (f"released the ring {pl['centre_distance_mm']:.2f} mm from the orange centre "
                    f"(limit {pl['inside_limit_mm']:.2f} mm)")
        else:
            what = f"ring inside but not resting flat (tilt {pl['tilt_deg']:.1f} deg)"
        return {"label": OTHER, "evidence": ev, "summary": what}
    c = closures[-1]
    h, rho, app = c["height_above_rim_mm"], c["in_plane_from_centre_mm"], c["approach_from_vertical_deg"]
    near_vertical = app is not None and app <= cfg.vertical_deg
    app_txt = "no approach" if app is None else f"approach {app:.0f} deg from vertical"
    at_rim = abs(c["e_s_mm"]) <= g.pad_length / 2  # the wire is level with the pads
    if cfg.slip_min_mm <= h <= cfg.slip_max_mm and near_vertical and not at_rim:
        return {"label": SLIPPAGE, "evidence": ev,
                "summary": f"closed {h:.2f} mm above the rim, {app_txt}"}
    if at_rim and cfg.misreach_min_mm <= rho <= cfg.misreach_max_mm and c["jaws_outside_annulus"]:
        note = (f"; RCM drift {c['drift_at_closure_mm']:.2f} mm > {cfg.drift_mm:g} mm"
                if c["drift_at_closure_mm"] > cfg.drift_mm else
                f"; RCM drift {c['drift_at_closure_mm']:.2f} mm")
        return {"label": MISREACH, "evidence": ev, "summary": (
            f"tip {rho:.2f} mm from the ring centre, jaws outside the annulus{note}")}
    if rho > g.black.outer_radius + cfg.misreach_min_mm:
        what = (f"closed away from the ring: tip {rho:.2f} mm from its centre, {h:.2f} mm above "
                f"the rim, {app_txt}")
    elif not at_rim:
        what = (f"closed with the pads off the wire's height: {h:.2f} mm above the rim, "
                f"{rho:.2f} mm from the centre, {app_txt}")
    elif c["jaws_outside_annulus"]:
        what = f"closed beside the wire: tip {rho:.2f} mm from the centre, {h:.2f} mm above the rim"
    else:
        what = f"wire between the jaws ({h:.2f} mm above the rim) but the ring never lifted"
    return {"label": OTHER, "evidence": ev, "summary": what}


# --- the stage ------------------------------------------------------------------------
def trial_rows(cfg: FailureConfig) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The trials to classify: the rows of a complete rollout folder's rollouts.json."""
    root = cfg.rollouts
    if not root.is_dir():
        raise InputError("rollout directory not found", root)
    RN.verify_rollouts(root)
    index_path = root / RN.ROLLOUTS_INDEX
    index = RN.read_rollouts(root)
    rows = index["trials"]
    for r in rows:
        if not isinstance(r, dict):
            raise InputError("every trial row must be a JSON object", index_path, "trials")
        if not r.get("crashed") and not r.get("file"):
            raise InputError(f"trial {r.get('trial')} has no file and did not crash", index_path,
                             "trials")
        if r.get("file") and not (root / r["file"]).is_file() and not r.get("crashed"):
            raise InputError(f"trial {r.get('trial')}: file not found", root / r["file"])
    return rows, index


def check_trial_source(path: Path, index: dict[str, Any]) -> None:
    """Refuse a trial file made from another checkpoint than the one rollouts.json names."""
    want = (index.get("checkpoint") or {}).get("sha256")
    if want is None:
        return
    with F.open_h5(path, [F.RAW_FORMAT]) as f:
        got = [i.get("sha256") for i in F.read_provenance(f).get(F.A_INPUTS) or []]
    if want not in got:
        raise InputError(f"made from another checkpoint than rollouts.json names ({want[:12]}): "
                         "trials of two deployments are mixed", path, F.A_INPUTS)


def confusion(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Simulator true class (rows) against the classifier's label (columns)."""
    idx = {lab: i for i, lab in enumerate(LABELS)}
    m = np.zeros((len(LABELS), len(LABELS)), int)
    for r in rows:
        m[idx[r["true_class"]], idx[r["label"]]] += 1
    failed = [r for r in rows if r["true_class"] != SUCCESS]
    return {"labels": list(LABELS), "rows": "simulator true class", "columns": "classifier label",
            "matrix": m.tolist(), "agreement": float(np.trace(m) / max(1, m.sum())),
            "failure_agreement": (float(np.mean([r["agree"] for r in failed])) if failed else None),
            "n": int(m.sum())}


def run(cfg: FailureConfig, progress: Optional[ProgressFn] = None) -> FailureResult:
    """Classify every trial of cfg.rollouts and write failures.json."""
    progress = progress_or_default(progress)
    rows, index = trial_rows(cfg)
    g, known_id = known_phantom()
    if index.get("phantom_id") not in (None, known_id):
        raise InputError(f"rollouts are from phantom {index['phantom_id']}, not the simulated phantom "
                         f"{known_id} whose geometry the classifier measures", cfg.rollouts / RN.ROLLOUTS_INDEX,
                         "phantom_id")
    out_rows, inputs = [], [FD.manifest_record(cfg.rollouts), F.input_record(cfg.rollouts / RN.ROLLOUTS_INDEX)]
    if cfg.out_path.parent.resolve() == cfg.rollouts.resolve():
        FD.remove_temp_files(cfg.rollouts, (RN.FAILURES_FILE,))
    for k, r in enumerate(sorted(rows, key=lambda r: int(r.get("trial", 0)))):
        progress("classifying trials", k, len(rows))
        path = cfg.rollouts / r["file"] if r.get("file") else None
        base = {"trial": int(r.get("trial", k)), "file": r.get("file"), "seed": r.get("seed")}
        if r.get("crashed") or path is None or not path.is_file():
            true_cause = "crashed"
            res = {"label": OTHER, "evidence": {}, "summary": f"crashed: {r.get('reason') or 'no reason recorded'}"}
        else:
            inputs.append(F.input_record(path))
            check_trial_source(path, index)
            trial = read_trial(path)
            if trial["phantom_id"] not in (None, known_id):
                raise InputError(f"trial is from phantom {trial['phantom_id']}, not the simulated "
                                 f"phantom {known_id}", path, "/phantom/phantom_id")
            res = classify_trial(cfg, g, trial)
            true_cause = (trial["truth"].get("outcome") or {}).get("cause", "unknown")
        true_class = TRUE_CLASS.get(true_cause, OTHER)
        out_rows.append({**base, "success": res["label"] == SUCCESS, "label": res["label"],
                         "summary": res["summary"], "true_cause": true_cause, "true_class": true_class,
                         "agree": res["label"] == true_class, "evidence": res["evidence"]})
    progress("classifying trials", len(rows), len(rows))
    counts = {lab: sum(r["label"] == lab for r in out_rows) for lab in LABELS}
    conf = confusion(out_rows)
    n_success = counts[SUCCESS]
    result = FailureResult(out=cfg.out_path, rollouts=cfg.rollouts, n_trials=len(out_rows),
                           n_success=n_success, n_failed=len(out_rows) - n_success, counts=counts,
                           confusion=conf, trials=out_rows)
    F.write_json(cfg.out_path, {
        F.A_FORMAT: RN.FAILURES_FORMAT, F.A_VERSION: F.FORMAT_VERSION, F.A_STAGE: STAGE,
        F.A_RCMACT_VERSION: __version__, F.A_CONFIG: to_jsonable(cfg), F.A_INPUTS: inputs,
        "rollouts": str(cfg.rollouts), "phantom_id": known_id, "true_class_map": TRUE_CLASS,
        "n_trials": result.n_trials, "n_success": n_success, "n_failed": result.n_failed,
        "counts": counts, "confusion": conf, "trials": out_rows})
    return result

