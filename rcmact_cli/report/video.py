"""One rollout trial as a video, a still and a keyframe strip (OpenCV), from its recorded file.

A trial file (`simulate rollout`, raw format with /truth) holds everything drawn: both
cameras' JPEG frames with their stamps and camera matrices P (C0 mm -> px), the targets sent
(/command, robot frame), and per control step the true tip (C0), the true robot/eye
transform (R, d), the black ring's centre and whether it is held. Each video frame is one
left frame beside the right frame exposed nearest to it, both enlarged `scale` times, with
  - the actual tip (/truth/tip) as a green circle,
  - the commanded tip (/command/q x, y, z, mapped into C0 with that step's true R, d:
    p0 = R^T (p - d), paper eq. 3) as a magenta cross,
both projected with each camera's P, and a bar below: time, the commanded gripper, whether
the ring is held, and a timeline with the grasps (green) and releases (orange) of
/truth/grasped. Nothing is simulated again: the frames are the ones the policy saw.

Frame times: a camera stamp is its exposure plus the camera's latency and clock offset
(sim/env.py); the truth is read at the exposure, with the offsets of /truth attr `timing`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core import geometry as G
from rcmact_cli.core import runs as RN
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.images import frames_encoding, read_frame

VIDEO_FILE = "rollout.mp4"
STILL_FILE = "rollout_still.png"
KEYFRAMES_FILE = "keyframes.png"
BAR_PX = 40  # the info bar under the views
LABEL_PX = 22  # the label over each keyframe tile
ACTUAL, COMMANDED = (60, 220, 60), (230, 60, 230)  # RGB
GRASP, RELEASE = (60, 220, 60), (255, 150, 0)
FONT = cv2.FONT_HERSHEY_SIMPLEX
RING = F.TRUTH + "/rings/black/pos"
NEEDED = (F.TRUTH + "/t_ns", F.TRUTH + "/tip", F.TRUTH + "/R", F.TRUTH + "/d", F.TRUTH + "/grasped", RING,
          f"{F.COMMAND}/{F.Q}")


@dataclass
class Trial:
    """What is drawn of one trial file: frames (RGB), stamps (ns) and the truth per control step."""

    path: Path
    frames: dict[str, list[np.ndarray]]
    exposure_ns: dict[str, np.ndarray]  # per camera (M,)
    P: dict[str, np.ndarray]  # (3, 4) C0 mm -> px of the recorded frames
    t_ns: np.ndarray  # (T,) control steps
    tip: np.ndarray  # (T, 3) C0 mm
    commanded: np.ndarray  # (T, 3) C0 mm
    gripper_cmd: np.ndarray  # (T,) 0 open .. 1 closed
    grasped: np.ndarray  # (T,) bool
    ring: np.ndarray  # (T, 3) C0 mm, the black ring's centre
    outcome: dict[str, Any] = field(default_factory=dict)

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of one recorded frame."""
        h, w = self.frames["left"][0].shape[:2]
        return w, h


def choose_trial(path: Path) -> Path:
    """A trial file as given, or a rollouts folder's first successful trial (else its first
    recorded one); the folder is read only if complete (its manifest verified)."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.exists():
        raise InputError("rollout trial or folder not found", path, "--video")
    RN.verify_rollouts(path)
    rows = [r for r in RN.read_rollouts(path)["trials"] if r.get("file")]
    if not rows:
        raise InputError("no trial recorded a file (every trial crashed)", path / RN.ROLLOUTS_INDEX, "trials")
    best = next((r for r in rows if (r.get("outcome") or {}).get("success")), rows[0])
    return path / best["file"]


def read_trial(path: Path) -> Trial:
    """The frames, stamps and truth of a simulated trial file, each key checked."""
    with F.open_h5(path, (F.RAW_FORMAT, F.EPISODE_FORMAT)) as f:
        for key in NEEDED + tuple(F.camera_key(c, n) for c in ("left", "right") for n in (F.FRAMES, F.T_NS)):
            if key not in f:
                raise InputError("missing: the video needs a simulated trial's /truth, /command and both "
                                 "cameras", path, key)
        P, frames, exposure = {}, {}, {}
        tr = f[F.TRUTH]
        timing = json.loads(F.attr_str(tr.attrs["timing"])) if "timing" in tr.attrs else {}
        for cam in ("left", "right"):
            grp = f[f"{F.CAMERA}/{cam}"]
            if F.A_P not in grp.attrs or np.shape(grp.attrs[F.A_P]) != (3, 4):
                raise InputError("missing or not (3, 4): the camera matrix", path, f"{F.CAMERA}/{cam} attr {F.A_P}")
            P[cam] = np.asarray(grp.attrs[F.A_P], np.float64)
            ds = f[F.camera_key(cam, F.FRAMES)]
            enc = frames_encoding(ds)
            frames[cam] = [read_frame(ds, i, enc) for i in range(len(ds))]
            if not frames[cam] or any(im is None for im in frames[cam]):
                raise InputError("no frames, or a frame that does not decode", path, F.camera_key(cam, F.FRAMES))
            lag_ms = (timing.get("latency_ms") or {}).get(cam, 0.0) + timing.get("clock_offset_ms", 0.0)
            exposure[cam] = f[F.camera_key(cam, F.T_NS)][()] - int(round(lag_ms * 1e6))
        t_ns = tr["t_ns"][()]
        command = f[f"{F.COMMAND}/{F.Q}"][()]
        if len(command) != len(t_ns):
            raise InputError(f"has {len(command)} rows, /truth/t_ns {len(t_ns)}: not one per control step",
                             path, f"{F.COMMAND}/{F.Q}")
        R, d = tr["R"][()], tr["d"][()]
        commanded = np.stack([G.apply_inverse(R[k], d[k], command[k, :3]) for k in range(len(t_ns))]) \
            if len(t_ns) else np.zeros((0, 3))
        outcome = json.loads(F.attr_str(tr.attrs["outcome"])) if "outcome" in tr.attrs else {}
        return Trial(path=Path(path), frames=frames, exposure_ns=exposure, P=P, t_ns=t_ns,
                     tip=tr["tip"][()], commanded=commanded, gripper_cmd=command[:, 4],
                     grasped=tr["grasped"][()].astype(bool), ring=f[RING][()], outcome=outcome)


def project(P: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(2,) pixel-edge coordinates (u right, v down) of a C0 point (3,) under camera matrix P."""
    x = P @ np.append(p, 1.0)
    return x[:2] / x[2]


def events(trial: Trial) -> list[tuple[int, str]]:
    """(control step, 'grasp' | 'release') at each change of /truth/grasped."""
    change = np.flatnonzero(np.diff(trial.grasped.astype(np.int8)))
    return [(int(k + 1), "grasp" if trial.grasped[k + 1] else "release") for k in change]


def _step_at(trial: Trial, t_ns: int) -> int:
    """The last control step at or before t_ns (the first if none)."""
    return max(0, int(np.searchsorted(trial.t_ns, t_ns, side="right")) - 1)


def _pair(trial: Trial) -> list[tuple[int, int, int]]:
    """(left frame, right frame exposed nearest to it, control step) per video frame."""
    le, re = trial.exposure_ns["left"], trial.exposure_ns["right"]
    j = np.clip(np.searchsorted(re, le), 1, len(re) - 1) if len(re) > 1 else np.zeros(len(le), int)
    if len(re) > 1:
        j = np.where(np.abs(re[j - 1] - le) <= np.abs(re[j] - le), j - 1, j)
    return [(i, int(j[i]), _step_at(trial, int(le[i]))) for i in range(len(le))]


def _view(trial: Trial, cam: str, frame: int, step: int, scale: int) -> np.ndarray:
    """One camera's frame enlarged, the actual and commanded tips drawn (BGR)."""
    img = cv2.resize(trial.frames[cam][frame], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    img = np.ascontiguousarray(img[:, :, ::-1])
    r = max(3, 2 * scale)
    for p, colour, marker in ((trial.tip[step], ACTUAL, None), (trial.commanded[step], COMMANDED, cv2.MARKER_CROSS)):
        u, v = project(trial.P[cam], p) * scale - 0.5  # pixel edges -> pixel centres
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        pt, bgr = (int(round(u)), int(round(v))), colour[::-1]
        if marker is None:
            cv2.circle(img, pt, r, bgr, 2, cv2.LINE_AA)
        else:
            cv2.drawMarker(img, pt, bgr, marker, 2 * r + 2, 2, cv2.LINE_AA)
    return img


def _bar(trial: Trial, step: int, width: int, marks: list[tuple[int, str]]) -> np.ndarray:
    """The info bar: time, gripper command, held or not, and the timeline with its events."""
    bar = np.full((BAR_PX, width, 3), 24, np.uint8)
    t = (trial.t_ns[step] - trial.t_ns[0]) / 1e9
    text = (f"t {t:5.1f} s   gripper {'closed' if trial.gripper_cmd[step] >= 0.5 else 'open'}   "
            f"{'ring held' if trial.grasped[step] else 'ring free'}")
    cv2.putText(bar, text, (6, 15), FONT, 0.42, (235, 235, 235), 1, cv2.LINE_AA)
    legend = [("o actual tip", ACTUAL), ("+ commanded", COMMANDED)]
    x = width - 190
    for label, colour in legend:
        cv2.putText(bar, label, (x, 15), FONT, 0.42, colour[::-1], 1, cv2.LINE_AA)
        x += 95
    n = max(len(trial.t_ns) - 1, 1)
    y0, y1, x0, x1 = 24, 34, 6, width - 6
    cv2.rectangle(bar, (x0, y0), (x1, y1), (90, 90, 90), 1)
    cv2.rectangle(bar, (x0, y0), (x0 + int((x1 - x0) * step / n), y1), (140, 140, 140), -1)
    for k, kind in marks:
        xk = x0 + int((x1 - x0) * k / n)
        cv2.line(bar, (xk, y0 - 3), (xk, y1 + 3), (GRASP if kind == "grasp" else RELEASE)[::-1], 2)
    return bar


def _frame(trial: Trial, pair: tuple[int, int, int], scale: int, marks: list[tuple[int, str]]) -> np.ndarray:
    """One video frame (BGR): left | right with the tips, then the bar; an event's name over the
    views for half a second after it."""
    i, j, step = pair
    views = np.concatenate([_view(trial, "left", i, step, scale), _view(trial, "right", j, step, scale)], axis=1)
    recent = [(k, kind) for k, kind in marks if 0 <= trial.t_ns[step] - trial.t_ns[k] < 5e8]
    if recent:
        kind = recent[-1][1]
        cv2.putText(views, kind.upper(), (10, 28), FONT, 0.8, (GRASP if kind == "grasp" else RELEASE)[::-1], 2,
                    cv2.LINE_AA)
    return np.concatenate([views, _bar(trial, step, views.shape[1], marks)], axis=0)


def closest_approach(trial: Trial) -> int:
    """The control step at which the tip came nearest the black ring's centre."""
    return int(np.argmin(np.linalg.norm(trial.tip - trial.ring, axis=1)))


def keyframe_steps(trial: Trial, pairs: list[tuple[int, int, int]], n: int = 5) -> list[tuple[int, str]]:
    """(video frame, label) of the keyframes: start, first grasp (else the closest approach to
    the ring), halfway to the release, release, end; where a moment did not happen, the frame
    farthest from those taken instead."""
    steps = np.array([p[2] for p in pairs])
    ev = events(trial)
    grasp = next((k for k, kind in ev if kind == "grasp"), None)
    release = next((k for k, kind in ev if kind == "release" and grasp is not None and k > grasp), None)
    wanted = [(0, "start")]
    if grasp is None:
        wanted.append((closest_approach(trial), "closest"))
    else:
        wanted.append((grasp, "grasp"))
        if release is not None:
            wanted += [((grasp + release) // 2, "transport"), (release, "release")]
    wanted.append((int(steps[-1]), "end"))
    out: dict[int, str] = {}
    for k, label in wanted:
        out.setdefault(int(min(np.searchsorted(steps, k), len(pairs) - 1)), label)
    while len(out) < min(n, len(pairs)):  # the frame farthest from those taken
        f = max(range(len(pairs)), key=lambda x: min(abs(x - g) for g in out))
        out[f] = ""
    return sorted(out.items())


def _write_png(path: Path, bgr: np.ndarray) -> Path:
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise InputError("PNG encoding failed", path)
    with F.atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return path


def write_media(trial_file: Path, out: Path, scale: int = 3) -> dict[str, Any]:
    """Write OUT/rollout.mp4, OUT/rollout_still.png (the grasp, else the closest approach) and
    OUT/keyframes.png of one trial; returns their record for report.json."""
    trial = read_trial(trial_file)
    pairs = _pair(trial)
    marks = events(trial)
    w, h = trial.size
    size = (2 * w * scale, h * scale + BAR_PX)
    dt = np.diff(trial.exposure_ns["left"])
    fps = float(round(1e9 / np.median(dt), 2)) if len(dt) else 30.0
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with F.atomic_path(out / VIDEO_FILE) as tmp:
        mp4 = tmp.with_name(tmp.name + ".mp4")  # OpenCV picks the container by the file's extension
        try:
            vw = cv2.VideoWriter(str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
            if not vw.isOpened():
                raise InputError("OpenCV cannot write MP4 (mp4v) here", out / VIDEO_FILE)
            for p in pairs:
                vw.write(_frame(trial, p, scale, marks))
            vw.release()
            os.replace(mp4, tmp)
        finally:
            mp4.unlink(missing_ok=True)
    keys = keyframe_steps(trial, pairs)
    still = next(f for f, label in keys if label in ("grasp", "closest"))
    _write_png(out / STILL_FILE, _frame(trial, pairs[still], scale, marks))
    tile_scale = max(1, scale - 1)
    tiles = []
    for f, label in keys:
        i, j, step = pairs[f]
        t = (trial.t_ns[step] - trial.t_ns[0]) / 1e9
        head = np.full((LABEL_PX, w * tile_scale, 3), 24, np.uint8)
        cv2.putText(head, f"{label} {t:.1f} s".strip(), (4, 16), FONT, 0.45, (235, 235, 235), 1, cv2.LINE_AA)
        tiles.append(np.concatenate([head, _view(trial, "left", i, step, tile_scale),
                                     _view(trial, "right", j, step, tile_scale)], axis=0))
    _write_png(out / KEYFRAMES_FILE, np.concatenate(tiles, axis=1))
    return {"trial": F.input_record(trial_file), "outcome": trial.outcome, "video": VIDEO_FILE,
            "still": STILL_FILE, "keyframes_png": KEYFRAMES_FILE, "frames": len(pairs), "fps": fps,
            "size": list(size), "scale": scale,
            "keyframes": [{"frame": f, "label": label,
                           "t_s": round(float((trial.t_ns[pairs[f][2]] - trial.t_ns[0]) / 1e9), 3)}
                          for f, label in keys],
            "events": [{"step": k, "kind": kind, "t_s": round(float((trial.t_ns[k] - trial.t_ns[0]) / 1e9), 3)}
                       for k, kind in marks]}
