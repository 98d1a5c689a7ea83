"""Recorder: writes a simulated episode (demo or policy rollout) in the rig's raw format.

Everything outside /truth is what the rig records (docs/formats.md): proprio and command
at the control rate with jitter, each camera on its own jittery clock with dropped
frames, the fiducial touches in the robot frame, the phantom's fiducials in C0. /truth
holds what only a simulator knows, per control step (C0, mm):
  t_ns (T,), R (T,3,3), d (T,3)        robot/eye transform (drift trajectory)
  tip (T,3), grasped (T,) int8, rcm_error (T,) mm
  rings/<name>/pos (T,3), rings/<name>/quat (T,4) wxyz
  contacts/<floor|wall>_<count|depth|force> (T,)   depth mm, force mN (stiffness model)
  attrs: R0, d0, outcome (JSON), events (JSON), plan (JSON), seed (JSON)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

import h5py
import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core.config import to_jsonable
from rcmact_cli.core.images import encode_jpeg

SOURCE = "rcmact-sim"


class Recorder:
    """Collects one episode's streams step by step, then writes one raw HDF5 file."""

    def __init__(self, encoding: str = "jpeg", jpeg_quality: int = 90):
        if encoding not in ("jpeg", "raw"):
            raise ValueError(f"encoding must be 'jpeg' or 'raw', got {encoding!r}")
        self.encoding, self.quality = encoding, jpeg_quality

    def start(self, env, fiducials: dict[int, tuple[np.ndarray, int]]) -> None:
        """Begin recording at the env's current state; `fiducials` from env.touch_fiducials."""
        self.env = env
        self.fiducials = fiducials
        self.proprio_t: list[int] = []
        self.proprio_q: list[np.ndarray] = []
        self.command_q: list[np.ndarray] = []
        self.hand_q: list[np.ndarray] = []
        self.frames: dict[str, list[tuple[int, np.ndarray]]] = {c: [] for c in env.g.cameras}
        self.truth: dict[str, list] = {k: [] for k in (
            "t_ns", "R", "d", "tip", "grasped", "rcm_error", "black_pos", "black_quat",
            "orange_pos", "orange_quat", "floor_count", "floor_depth", "floor_force",
            "wall_count", "wall_depth", "wall_force")}

    def add(self, obs, info, command: np.ndarray | None = None, hand: np.ndarray | None = None) -> None:
        """Record one control step: its observation, truth, and the target that was sent."""
        self.proprio_t.append(obs.t_ns)
        self.proprio_q.append(obs.qpos.copy())
        if command is not None:
            self.command_q.append(np.asarray(command, float).copy())
        if hand is not None:
            self.hand_q.append(np.asarray(hand, float).copy())
        for cam, (t_ns, img) in obs.new_frames.items():
            self.frames[cam].append((t_ns, encode_jpeg(img, self.quality)
                                     if self.encoding == "jpeg" else img))
        T = self.truth
        T["t_ns"].append(self.env.t0_ns + int(round(info.t * 1e9)))
        T["R"].append(info.R)
        T["d"].append(info.d)
        T["tip"].append(info.tip_c0)
        T["grasped"].append(int(info.grasped))
        T["rcm_error"].append(info.rcm_error_mm)
        for r in ("black", "orange"):
            T[f"{r}_pos"].append(info.rings[r][0])
            T[f"{r}_quat"].append(info.rings[r][1])
        for k, v in info.contacts.items():
            T[k].append(v)

    def write(self, path: str | Path, episode_id: str, prov: F.Provenance,
              outcome: dict[str, Any], extra: dict[str, Any] | None = None,
              more: Callable[[h5py.File], None] | None = None) -> Path:
        """Write the raw episode atomically; returns its path. `more(f)` adds the caller's
        groups (a rollout's runtime records) to the open file."""
        env, g = self.env, self.env.g
        path = Path(path)
        with F.create_h5(path, prov) as f:
            f.attrs[F.A_EPISODE_ID] = episode_id
            f.attrs[F.A_LENGTH_UNIT] = F.LENGTH_UNIT
            f.attrs[F.A_MOTION_SCALE] = float(env.motion_scale)
            f.attrs[F.A_SOURCE] = SOURCE
            _ds(f, f"{F.PROPRIO}/{F.T_NS}", np.asarray(self.proprio_t, np.int64))
            _ds(f, f"{F.PROPRIO}/{F.Q}", np.asarray(self.proprio_q, np.float64))
            if self.command_q:
                _ds(f, f"{F.COMMAND}/{F.T_NS}", np.asarray(self.proprio_t, np.int64))
                _ds(f, f"{F.COMMAND}/{F.Q}", np.asarray(self.command_q, np.float64))
            if self.hand_q:
                _ds(f, f"{F.CONTROLLER}/{F.T_NS}", np.asarray(self.proprio_t, np.int64))
                _ds(f, f"{F.CONTROLLER}/{F.Q}", np.asarray(self.hand_q, np.float64))
            K = g.intrinsics(env.config.image_width, env.config.image_height)
            for cam, frames in self.frames.items():
                grp = f.create_group(f"{F.CAMERA}/{cam}")
                grp.attrs[F.A_K] = K
                grp.attrs[F.A_P] = g.projection(cam, env.config.image_width, env.config.image_height)
                _ds(f, F.camera_key(cam, F.T_NS), np.asarray([t for t, _ in frames], np.int64))
                if self.encoding == "jpeg":
                    ds = grp.create_dataset(F.FRAMES, shape=(len(frames),),
                                            dtype=h5py.vlen_dtype(np.uint8), track_times=False)
                    if frames:  # one write: element by element costs ~0.2 ms a frame
                        bufs = np.empty(len(frames), object)
                        for i, (_, buf) in enumerate(frames):  # one by one, and write_direct:
                            bufs[i] = buf  # buffers of one length (one frame) would read as a 2-D array
                        ds.write_direct(bufs)
                    ds.attrs[F.A_ENCODING] = "jpeg"
                else:
                    H, W = env.config.image_height, env.config.image_width
                    ds = grp.create_dataset(F.FRAMES, shape=(len(frames), H, W, 3), dtype=np.uint8,
                                            chunks=(1, H, W, 3) if frames else None, track_times=False)
                    if frames:
                        ds[...] = np.stack([img for _, img in frames])
            ids = sorted(self.fiducials)
            _ds(f, F.FID_IDS, np.asarray(ids, np.int64))
            _ds(f, F.FID_P, np.asarray([self.fiducials[i][0] for i in ids], np.float64))
            _ds(f, F.FID_T, np.asarray([self.fiducials[i][1] for i in ids], np.int64))
            if env.fiducial_checks:
                cids = sorted(env.fiducial_checks)
                _ds(f, F.FID_CHECK_IDS, np.asarray(cids, np.int64))
                _ds(f, F.FID_CHECK_P, np.asarray([env.fiducial_checks[i][0] for i in cids], np.float64))
                _ds(f, F.FID_CHECK_T, np.asarray([env.fiducial_checks[i][1] for i in cids], np.int64))
            ref = g.fiducials()
            _ds(f, F.PHANTOM_REF, np.asarray([ref[i] for i in ids], np.float64))
            f[F.PHANTOM].attrs["phantom_id"] = F.phantom_id(phantom_geometry_dict(g))
            self._write_truth(f, outcome, extra or {})
            if more is not None:
                more(f)
        return path

    def _write_truth(self, f: h5py.File, outcome: dict[str, Any], extra: dict[str, Any]) -> None:
        T, env = self.truth, self.env
        tr = f.create_group(F.TRUTH)
        _ds(f, f"{F.TRUTH}/t_ns", np.asarray(T["t_ns"], np.int64))
        for k in ("R", "d", "tip", "rcm_error"):
            _ds(f, f"{F.TRUTH}/{k}", np.asarray(T[k], np.float64))
        _ds(f, f"{F.TRUTH}/grasped", np.asarray(T["grasped"], np.int8))
        for r in ("black", "orange"):
            _ds(f, f"{F.TRUTH}/rings/{r}/pos", np.asarray(T[f"{r}_pos"], np.float64))
            _ds(f, f"{F.TRUTH}/rings/{r}/quat", np.asarray(T[f"{r}_quat"], np.float64))
        for k in ("floor_count", "wall_count"):
            _ds(f, f"{F.TRUTH}/contacts/{k}", np.asarray(T[k], np.int32))
        for k in ("floor_depth", "wall_depth"):
            _ds(f, f"{F.TRUTH}/contacts/{k}", np.asarray(T[k], np.float64))
        for k in ("floor_force", "wall_force"):  # mN
            _ds(f, f"{F.TRUTH}/contacts/{k}", np.asarray(T[k], np.float64))
        tr.attrs["R0"] = env.R0
        tr.attrs["d0"] = env.d0
        tr.attrs["drift"] = bool(env.drift)
        if env.drift:  # how far the retina centre moved in the robot frame over the recording
            d = np.asarray(T["d"], np.float64)
            tr.attrs["drift_mm"] = float(np.linalg.norm(d - d[0], axis=1).max()) if len(d) else 0.0
            tr.attrs["drift_rate_mm_s"] = np.asarray(env.drift_rate, np.float64)
        if env.rig.name != "ideal":  # the ideal rig's files stay those of the original simulator
            tr.attrs["rig"] = json.dumps(env.rig.to_dict(), sort_keys=True)
            tr.attrs["timing"] = json.dumps(env.timing, sort_keys=True)
            tr.attrs["lighting"] = json.dumps(env.lighting, sort_keys=True)
            if env.retina.curved:
                tr.attrs["retina"] = json.dumps(env.retina.to_dict(), sort_keys=True)
        tr.attrs["outcome"] = json.dumps(to_jsonable(outcome), sort_keys=True)
        tr.attrs["events"] = json.dumps(to_jsonable(env.events), sort_keys=True)
        for k, v in extra.items():
            tr.attrs[k] = json.dumps(to_jsonable(v), sort_keys=True)


def _ds(f: h5py.File, key: str, arr: np.ndarray) -> h5py.Dataset:
    return f.create_dataset(key, data=arr, track_times=False)


def phantom_geometry_dict(g) -> dict[str, Any]:
    """The geometry block of phantom.json: what identifies this phantom."""
    return {"model": "rcmact-sim-eye", "eye_inner_radius_mm": g.eye_inner_radius,
            "eye_centre_mm": list(g.eye_centre), "port_mm": list(g.port),
            "black_ring": {"inner_diameter_mm": g.black.inner_diameter, "wire_mm": g.black.wire_diameter},
            "orange_ring": {"inner_diameter_mm": g.orange.inner_diameter, "wire_mm": g.orange.wire_diameter},
            "jaw_opening_mm": g.jaw_opening, "cameras": list(g.cameras),
            "fiducials_c0_mm": {str(i): list(p) for i, p in g.fiducials().items()}}


def read_truth(f: h5py.File) -> dict[str, Any]:
    """The /truth group of an open simulated file as arrays and decoded attrs."""
    tr = f[F.TRUTH]
    out: dict[str, Any] = {}
    tr.visititems(lambda k, v: out.__setitem__(k, v[()]) if isinstance(v, h5py.Dataset) else None)
    for k, v in tr.attrs.items():
        out[k] = json.loads(v) if isinstance(v, str) else v
    return out
