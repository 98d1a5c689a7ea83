"""Calibrate: per-episode RCM realignment into the common frame C0 (paper Sec. III-B).

For each episode, solve p_i(tau) = R p_i(0) + d from the fiducials touched at its start
(eq. 2), store (R, d) and the residuals, and remap every position of states and actions by
p' = R^T (p - d) (eq. 3). Theta (instrument roll) and the gripper are left unchanged: the
roll is measured about the instrument's own shaft, which the frame change does not alter
to first order for the few-degree offsets a re-docked RCM produces (docs/pipeline.md).

C0 is, in order of precedence: --reference phantom.json; --reference-episode ID (that
episode's fiducials); a phantom.json in the input directory (carried there by ingest and
sync); the reference the episodes carry (`/phantom/fiducials_ref`, from the simulator or a
topic map's `[fiducials] reference`; every episode must carry the same). Without any of these
calibrate stops: a C0 taken silently from whichever episode comes first would move with the
episode set. The C0 used, where it came from and how it was chosen are recorded in every
calibrated file, in calibration.json and in the folder manifest (`c0`), and training and
deployment refuse a C0 that changed.

What three fiducials can say about the fit (docs/pipeline.md): the residuals of the
3-point fit (FRE) and the pairwise distance mismatches carry the same 3 degrees of
freedom. A true leave-one-out prediction is not identifiable from the remaining two points
(the rotation about their axis is free), so the leave-one-out figure reported here is the
2-point reduced model's prediction error, with that rotation taken from the reference: it
bounds the calibration error from above rather than measuring it.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core import folders as FD
from rcmact_cli.core import geometry as G
from rcmact_cli.core.config import ProgressFn, doc, progress_or_default
from rcmact_cli.core.errors import ConfigError, GeometryError, InputError

STAGE = "calibrate"
PROVENANCE_ATTRS = (F.A_FORMAT, F.A_VERSION, F.A_STAGE, F.A_RCMACT_VERSION, F.A_CONFIG, F.A_INPUTS)


@dataclass(frozen=True)
class CalibrateConfig:
    episodes: Path = doc(Path("synced"), help="Directory of synced episodes (rcmact sync output).")
    out: Path = doc(Path("calibrated"), help="Output directory for calibrated episodes.")
    reference: Optional[Path] = doc(None, help="phantom.json giving the fiducials in C0.")
    reference_episode: Optional[str] = doc(None, help="Episode id whose fiducials define C0.")
    fiducials: int = doc(3, help="Fiducials to use (1: translation only; 2: rotation about "
                                 "their axis from the reference; 3: full rigid fit).")
    force: bool = doc(False, help="Replace an existing --out that is not a complete calibrate output.")

    def __post_init__(self):
        if self.fiducials not in (1, 2, 3):
            raise ConfigError("fiducials", self.fiducials, "use 1, 2 or 3 fiducials")
        if self.reference is not None and self.reference_episode is not None:
            raise ConfigError("reference_episode", self.reference_episode,
                              "give --reference or --reference-episode, not both")


@dataclass
class CalibrateResult:
    out: Path
    reference: str  # where C0 came from
    reference_how: str  # how it was chosen: reference | reference_episode | phantom_file | episodes
    note: str  # what the chosen fiducial count can identify
    episodes: list[dict] = field(default_factory=list)
    holdout: dict = field(default_factory=dict)  # fiducial count -> hold-out residual statistics


# Table II / Fig. 3b: hold-out residual median and 95th percentile (px) for 1, 2, 3 fiducials;
# the 95th percentile of 3 is "~20.7 % of the marker baseline", which puts the baseline at
# 82.4 / 0.207 = 398 px and makes every row a fraction of it (docs/pipeline.md).
PAPER_HOLDOUT_PX = {1: (138.6, 271.4), 2: (76.3, 154.9), 3: (41.7, 82.4)}
PAPER_BASELINE_PX = 82.4 / 0.207

NOTES = {
    1: "1 fiducial: translation only; rotation assumed equal to the reference (identity)",
    2: "2 fiducials: rotation about the line through them is not observable and is taken "
       "from the reference (minimal rotation aligning the pair)",
    3: "3 fiducials: full rigid fit; leave-one-out uses the 2-point reduced model, an upper bound",
}


def load_fiducials(f, path: Path) -> dict[int, np.ndarray]:
    ids = f[F.FID_IDS][()]
    p = f[F.FID_P][()]
    return {int(i): p[k] for k, i in enumerate(ids)}


def episodes_reference(files: list[Path]) -> Optional[dict[int, np.ndarray]]:
    """The C0 fiducials the episodes carry (/phantom/fiducials_ref), None if none carries one;
    refused if they disagree."""
    ref, first = None, None
    for p in files:
        with F.open_h5(p) as f:
            if F.PHANTOM_REF not in f:
                continue
            mine = dict(zip(f[F.FID_IDS][()].tolist(), f[F.PHANTOM_REF][()]))
        if ref is None:
            ref, first = mine, p
        elif sorted(mine) != sorted(ref) or any(not np.allclose(mine[i], ref[i], rtol=0, atol=1e-9) for i in ref):
            raise InputError(f"carries another C0 reference than {first.name}; give --reference", p,
                             "/" + F.PHANTOM_REF)
    return ref


def resolve_reference(cfg: CalibrateConfig, files: list[Path]) -> tuple[dict[int, np.ndarray], str, str]:
    """(C0 fiducials, where they came from, how that was chosen)."""
    if cfg.reference is not None:
        return F.read_phantom(cfg.reference)["fiducials"], str(cfg.reference), "reference"
    if cfg.reference_episode is not None:
        for p in files:
            with F.open_h5(p) as f:
                if F.episode_id(f) == cfg.reference_episode:
                    return load_fiducials(f, p), f"episode {cfg.reference_episode}", "reference_episode"
        raise InputError(f"no episode with id {cfg.reference_episode!r}", cfg.episodes,
                         "--reference-episode")
    carried = episodes_reference(files)
    ph = cfg.episodes / F.PHANTOM_FILE
    if ph.is_file():
        ref = F.read_phantom(ph)["fiducials"]
        if carried is not None and (sorted(carried) != sorted(ref) or any(
                not np.allclose(carried[i], ref[i], rtol=0, atol=1e-9) for i in ref)):
            raise InputError("the episodes' /phantom/fiducials_ref differs from this phantom.json; "
                             "give --reference", ph, "fiducials")
        return ref, str(ph), "phantom_file"
    if carried is not None:
        return carried, "the episodes' /phantom/fiducials_ref", "episodes"
    raise InputError("no C0 reference: no phantom.json and no /phantom/fiducials_ref in the "
                     "episodes; give --reference phantom.json, or --reference-episode ID to take "
                     "one episode's fiducials as C0", cfg.episodes, "--reference")


def holdout_residual(ref: dict[int, np.ndarray], meas: dict[int, np.ndarray],
                     checks: dict[int, np.ndarray]) -> Optional[dict]:
    """The hold-out residual of one episode for 1, 2 and 3 fiducials (docs/pipeline.md).

    The held-out fiducial h is the one touched again after the calibration (`checks`), else
    the last shared id. The transform is fitted from the first N shared ids with the model
    `--fiducials N` uses, and the residual is the distance between where it puts h's
    reference point and a touch of h not in the fit: the check touch, or, without one, h's
    calibration touch (then N = 3 has no held-out touch and is left out). Fractions are of
    the marker baseline, the mean distance between the reference fiducials.
    """
    ids = sorted(set(ref) & set(meas))
    if len(ids) < 3:
        return None
    ids = ids[:3]
    held = next((i for i in sorted(checks) if i in ids), None)
    h = ids[-1] if held is None else held
    m_h = meas[h] if held is None else checks[held]
    x = np.stack([ref[i] for i in ids])
    baseline = float(np.mean([np.linalg.norm(x[i] - x[j]) for i in range(3) for j in range(i + 1, 3)]))
    out = {"fiducial": h, "held_out_touch": "check" if held is not None else "calibration",
           "baseline_mm": baseline, "residual_mm": {}, "fraction": {}}
    for n in (1, 2, 3):
        used = ids[:n]
        if held is None and h in used:
            continue
        try:
            R, d = G.fit_rigid(x[:n], np.stack([meas[i] for i in used]))
        except GeometryError:
            continue
        r = float(np.linalg.norm(G.apply(R, d, ref[h]) - m_h))
        out["residual_mm"][str(n)] = r
        out["fraction"][str(n)] = r / baseline
    return out


def holdout_summary(episodes: list[dict], exclude: Optional[str] = None) -> dict:
    """Median and 95th percentile of the hold-out residual per fiducial count over frames: each
    episode counts once per synced row, as the paper's statistic runs over frames; the
    reference episode (`exclude`) is left out. With the paper's rows beside them."""
    rows = {}
    for n in ("1", "2", "3"):
        frac, mm, w = [], [], []
        for e in episodes:
            h = e.get("holdout")
            if e["episode_id"] == exclude or not h or n not in h["fraction"]:
                continue
            frac.append(h["fraction"][n])
            mm.append(h["residual_mm"][n])
            w.append(e["rows"])
        paper = PAPER_HOLDOUT_PX[int(n)]
        row = {"episodes": len(frac), "frames": int(sum(w)),
               "paper_median": paper[0] / PAPER_BASELINE_PX, "paper_p95": paper[1] / PAPER_BASELINE_PX}
        if frac:
            f_rep, mm_rep = np.repeat(frac, w), np.repeat(mm, w)
            row.update(median=float(np.median(f_rep)), p95=float(np.percentile(f_rep, 95)),
                       median_mm=float(np.median(mm_rep)), p95_mm=float(np.percentile(mm_rep, 95)))
        rows[n] = row
    return rows


def load_checks(f) -> dict[int, np.ndarray]:
    """The touches held out of the calibration (/fiducials/check_*), if the file has them."""
    if F.FID_CHECK_IDS not in f:
        return {}
    return {int(i): p for i, p in zip(f[F.FID_CHECK_IDS][()], f[F.FID_CHECK_P][()])}


def _truth_error(f, R: np.ndarray, d: np.ndarray) -> Optional[dict]:
    """Recovered vs true episode-start transform, where the simulator recorded the truth."""
    attrs = f[F.TRUTH].attrs if F.TRUTH in f else {}
    if "R0" not in attrs or "d0" not in attrs:
        return None
    Rt, dt = np.asarray(attrs["R0"]), np.asarray(attrs["d0"])
    if Rt.shape != (3, 3) or dt.shape != (3,):
        return None
    return {"rotation_error_deg": G.rotation_angle_deg(R.T @ Rt),
            "translation_error_mm": float(np.linalg.norm(d - dt))}


def calibrate_episode(src: Path, dst: Path, ref: dict, c0: dict, cfg: CalibrateConfig,
                      config_json: dict) -> dict:
    digest = F.sha256_async(src)
    with F.open_h5(src, [F.SYNCED_FORMAT]) as f:
        for cam in F.camera_list(f, src):
            if F.image_key(cam) not in f:
                raise InputError(f"camera {cam!r} listed in attr cameras has no frames", src,
                                 "/" + F.image_key(cam))
        fit = G.calibrate_points(ref, load_fiducials(f, src), cfg.fiducials, src)
        R, d = fit["R"], fit["d"]
        holdout = holdout_residual(ref, load_fiducials(f, src), load_checks(f))
        qpos, action = f[F.S_QPOS][()], f[F.S_ACTION][()]
        with F.create_h5(dst) as g:
            for k, v in f.attrs.items():
                if k not in PROVENANCE_ATTRS:
                    g.attrs[k] = v
            g.attrs["synced_config"] = f.attrs.get(F.A_CONFIG, "{}")
            for k in f:
                if k not in ("observations", F.S_ACTION):
                    f.copy(f[k], g, name=k)
            f.copy(f[F.S_IMAGES], g, name=F.S_IMAGES)
            for key, arr in ((F.S_QPOS, qpos), (F.S_ACTION, action)):
                remapped = arr.copy()
                remapped[:, :3] = G.apply_inverse(R, d, arr[:, :3])
                g[key] = remapped
            g[F.S_ROBOT_QPOS] = qpos
            g[F.S_ROBOT_ACTION] = action
            c = g.create_group(F.S_CALIB)
            c["R"], c["d"], c["residuals"] = R, d, fit["residuals"]
            c["ids"] = np.asarray(fit["ids"], np.int64)
            c["reference_ids"] = np.asarray(sorted(ref), np.int64)
            c["reference_p"] = np.stack([ref[i] for i in sorted(ref)])
            c.attrs["reference"] = c0["source"]
            c.attrs["reference_how"] = c0["how"]
            c.attrs["c0_id"] = c0["id"]
            c.attrs["n_fiducials"] = cfg.fiducials
            c.attrs["note"] = NOTES[cfg.fiducials]
            c.attrs["fre_rms_mm"] = fit["fre_rms_mm"]
            if holdout:
                c.attrs["holdout"] = json.dumps(holdout, sort_keys=True)
            truth = _truth_error(f, R, d)
            if truth:
                c.attrs["truth_error"] = json.dumps(truth)
            F.write_provenance(g, F.Provenance(format=F.CALIBRATED_FORMAT, stage=STAGE,
                                               config=config_json,
                                               inputs=[F.input_record(src, digest.result())]))
        return {"episode_id": F.episode_id(f), "file": dst.name,
                "offset_mm": fit["offset_mm"], "offset_deg": fit["offset_deg"],
                "fre_rms_mm": fit["fre_rms_mm"], "loo_mm": fit["loo_mm"],
                "distance_mismatch_mm": fit["distance_mismatch_mm"], "R": R, "d": d,
                "truth_error": truth, "holdout": holdout, "rows": int(len(qpos))}


def run(cfg: CalibrateConfig, progress: Optional[ProgressFn] = None) -> CalibrateResult:
    """Calibrate every synced episode of `cfg.episodes` into `cfg.out`."""
    progress = progress_or_default(progress)
    if cfg.out.resolve() == cfg.episodes.resolve():
        raise InputError("output directory is the input directory; choose another --out", cfg.out)
    FD.verify_folder(cfg.episodes, ("sync",))
    files = F.list_h5(cfg.episodes, "synced episodes")
    for p in files:
        with F.open_h5(p, [F.SYNCED_FORMAT]):
            pass
    ref, ref_source, how = resolve_reference(cfg, files)
    c0 = F.c0_record(ref, ref_source, how)
    config_json = {"reference": ref_source, "fiducials": cfg.fiducials}
    inputs = [FD.manifest_record(cfg.episodes)] + (
        [F.input_record(cfg.reference)] if cfg.reference is not None else [])
    result = CalibrateResult(out=cfg.out, reference=ref_source, reference_how=how, note=NOTES[cfg.fiducials])
    with FD.FolderOutput(cfg.out, STAGE, cfg.force) as out:
        for i, p in enumerate(files):
            progress("calibrate", i, len(files))
            result.episodes.append(calibrate_episode(p, out.path / p.name, ref, c0, cfg, config_json))
        progress("calibrate", len(files), len(files))
        ref_episode = cfg.reference_episode if how == "reference_episode" else None
        result.holdout = holdout_summary(result.episodes, exclude=ref_episode)
        ph = cfg.episodes / F.PHANTOM_FILE
        if ph.is_file():
            with F.atomic_path(out.path / F.PHANTOM_FILE) as tmp:
                shutil.copyfile(ph, tmp)
        F.write_json(out.path / F.CALIBRATION_SUMMARY, {
            **F.Provenance(F.CALIBRATION_FORMAT, STAGE, config_json, inputs).to_json(),
            "note": result.note, "c0": c0, "reference_fiducials": {str(k): v for k, v in ref.items()},
            "holdout": result.holdout, "episodes": result.episodes})
        out.publish(config_json, inputs, c0=c0)
    return result
