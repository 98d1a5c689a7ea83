"""File schemas: every HDF5 key, format name and version, provenance and atomic writes.

The schema lives here and in docs/formats.md, nowhere else. Stages address
datasets through these constants, never through retyped strings.

Frames: positions are in mm, angles in rad, times in int64 ns.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import h5py
import numpy as np

from rcmact_cli import __version__
from rcmact_cli.core.config import to_jsonable
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.faults import pause_point

# --- format names and versions -------------------------------------------------------
RAW_FORMAT = "rcmact-raw"  # what the rig (or the simulator) records
EPISODE_FORMAT = "rcmact-episode"  # ingest output: validated raw layout + provenance
SYNCED_FORMAT = "rcmact-synced"  # sync output: one clock, ACT-style layout
CALIBRATED_FORMAT = "rcmact-calibrated"  # calibrate output: synced layout in frame C0
PHANTOM_FORMAT = "rcmact-phantom"  # phantom.json: fiducials in C0
MANIFEST_FORMAT = "rcmact-manifest"  # manifest.json: a stage output folder's file list
SYNC_REPORT_FORMAT = "rcmact-sync-report"  # sync_report.json: per-episode sync quality
CALIBRATION_FORMAT = "rcmact-calibration"  # calibration.json: per-episode fits and C0
FORMAT_VERSION = 1
LENGTH_UNIT = "mm"

# --- side files of a data folder -----------------------------------------------------
MANIFEST = "manifest.json"
PHANTOM_FILE = "phantom.json"
SYNC_REPORT = "sync_report.json"
CALIBRATION_SUMMARY = "calibration.json"

# --- root attributes -----------------------------------------------------------------
A_FORMAT = "format"
A_VERSION = "format_version"
A_EPISODE_ID = "episode_id"
A_LENGTH_UNIT = "length_unit"
A_MOTION_SCALE = "motion_scale"
A_SOURCE = "source"
A_STAGE = "stage"
A_RCMACT_VERSION = "rcmact_version"
A_CONFIG = "config"  # resolved stage config, JSON
A_INPUTS = "inputs"  # JSON list of {"path", "sha256"}
A_ENCODING = "encoding"  # on an encoded frames dataset: "jpeg" | "png"
A_K = "K"  # on a camera group: 3x3 intrinsics
A_P = "P"  # on a camera group (raw) or an image dataset (synced): 3x4 C0 mm -> pixels

# --- raw / ingested episode layout ---------------------------------------------------
PROPRIO = "proprio"
COMMAND = "command"
CONTROLLER = "controller"  # simulator: unscaled hand commands
CAMERA = "camera"
CAMERAS = ("left", "right")
FIDUCIALS = "fiducials"
PHANTOM = "phantom"
TRUTH = "truth"  # simulator only
T_NS = "t_ns"
Q = "q"
FRAMES = "frames"
FID_IDS = "fiducials/ids"
FID_P = "fiducials/p"
FID_T = "fiducials/t_ns"
# Optional: touches made after the calibration and held out of it (the hold-out residual).
FID_CHECK_IDS = "fiducials/check_ids"
FID_CHECK_P = "fiducials/check_p"
FID_CHECK_T = "fiducials/check_t_ns"
PHANTOM_REF = "phantom/fiducials_ref"
Q_DIM = 5
Q_LABELS = ("x", "y", "z", "theta", "gripper")  # mm, mm, mm, rad, 0 open .. 1 closed
ENCODINGS = ("jpeg", "png")


def camera_key(cam: str, name: str) -> str:
    """Key of dataset `name` (t_ns | frames) of camera `cam` in a raw/ingested file."""
    return f"{CAMERA}/{cam}/{name}"


# --- synced / calibrated layout ------------------------------------------------------
S_T_NS = "t_ns"  # (T,) int64 grid times
S_QPOS = "observations/qpos"  # (T, 5) float64 state
S_ACTION = "action"  # (T, 5) float64 target state
S_IMAGES = "observations/images"  # group; one (T, H, W, 3) uint8 dataset per camera
S_SYNC = "sync"  # group: per-row time errors and quality attrs
S_CALIB = "calibration"  # group: R, d, residuals
S_ROBOT_QPOS = "robot_frame/qpos"  # calibrated only: qpos before realignment
S_ROBOT_ACTION = "robot_frame/action"  # calibrated only: action before realignment


def image_key(cam: str) -> str:
    """Key of camera `cam`'s frames in a synced/calibrated file."""
    return f"{S_IMAGES}/{cam}"


# --- hashing and provenance ----------------------------------------------------------
def sha256_file(path: str | Path, block: int = 8 << 20) -> str:
    """SHA-256 of a file (a directory: of its files in sorted order), streamed in blocks."""
    path = Path(path)
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        if path.is_dir():
            h.update(str(p.relative_to(path)).encode())
        with open(p, "rb") as f:
            while chunk := f.read(block):
                h.update(chunk)
    return h.hexdigest()


_hash_pool: ThreadPoolExecutor | None = None


def sha256_async(path: str | Path) -> Future:
    """Start hashing a file in a background thread (hashlib releases the GIL), so a stage
    can hash its input while it reads and writes it: provenance costs no extra wall time."""
    global _hash_pool
    if _hash_pool is None:
        _hash_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sha256")
    return _hash_pool.submit(sha256_file, path)


def input_record(path: str | Path, sha256: str | None = None) -> dict[str, str]:
    """A provenance row for one input file."""
    return {"path": str(path), "sha256": sha256 or sha256_file(path)}


@dataclass(frozen=True)
class Provenance:
    """What every stage output records about how it was made."""

    format: str
    stage: str
    config: dict[str, Any]
    inputs: list[dict[str, str]]
    format_version: int = FORMAT_VERSION
    rcmact_version: str = __version__

    def to_attrs(self) -> dict[str, Any]:
        return {
            A_FORMAT: self.format,
            A_VERSION: self.format_version,
            A_STAGE: self.stage,
            A_RCMACT_VERSION: self.rcmact_version,
            A_CONFIG: json.dumps(to_jsonable(self.config), sort_keys=True),
            A_INPUTS: json.dumps(self.inputs),
        }

    def to_json(self) -> dict[str, Any]:
        d = self.to_attrs()
        d[A_CONFIG] = to_jsonable(self.config)
        d[A_INPUTS] = self.inputs
        return d


def write_provenance(f: h5py.File, prov: Provenance) -> None:
    """Stamp provenance attrs on an open output file's root."""
    for k, v in prov.to_attrs().items():
        f.attrs[k] = v


def read_provenance(f: h5py.File) -> dict[str, Any]:
    """Provenance attrs of an open file, with config and inputs decoded."""
    out = {k: attr_str(f.attrs[k]) if isinstance(f.attrs[k], (bytes, str)) else f.attrs[k]
           for k in (A_FORMAT, A_VERSION, A_STAGE, A_RCMACT_VERSION) if k in f.attrs}
    for k in (A_CONFIG, A_INPUTS):
        if k in f.attrs:
            out[k] = json.loads(attr_str(f.attrs[k]))
    return out


def attr_str(v: Any) -> str:
    """An HDF5 string attribute as str."""
    return v.decode() if isinstance(v, bytes) else str(v)


# --- atomic writes -------------------------------------------------------------------
@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; rename it onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get ordinary permissions
    try:
        yield tmp
        pause_point("file")
        os.replace(tmp, path)
        pause_point("written")
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def create_h5(path: str | Path, prov: Provenance | None = None) -> Iterator[h5py.File]:
    """Open a new HDF5 file for writing, atomically: it appears at `path` only when complete."""
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w", track_order=True) as f:
            if prov is not None:
                write_provenance(f, prov)
            yield f


def write_json(path: str | Path, obj: Any) -> None:
    """Write JSON atomically, keys sorted, so re-runs give identical bytes."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(to_jsonable(obj), indent=2, sort_keys=True) + "\n")


def read_json(path: str | Path, what: str = "JSON file") -> Any:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found", path)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"not a valid {what}: {e.msg if hasattr(e, 'msg') else e}", path) from None


def read_record(path: str | Path, fmt: str, what: str) -> dict[str, Any]:
    """A JSON record of format `fmt`: refused, naming the file and key, if it is anything else."""
    d = read_json(path, what)
    if not isinstance(d, dict):
        raise InputError(f"not a {what}: the top level is a JSON {type(d).__name__}", path)
    if d.get(A_FORMAT) != fmt:
        raise InputError(f"format is {d.get(A_FORMAT)!r}, expected {fmt!r}", path, A_FORMAT)
    if d.get(A_VERSION) != FORMAT_VERSION:
        raise InputError(f"format_version {d.get(A_VERSION)!r} is not supported (this rcmact "
                         f"reads {FORMAT_VERSION})", path, A_VERSION)
    return d


def require(d: dict[str, Any], path: str | Path, types: dict[str, Any], prefix: str = "") -> None:
    """Refuse, naming the file and key, a record missing a key or holding a value of the wrong type."""
    names = {dict: "JSON object", list: "JSON list", str: "string", int: "integer", float: "number",
             bool: "boolean"}
    for key, t in types.items():
        if key not in d:
            raise InputError("missing", path, prefix + key)
        want = t if isinstance(t, tuple) else (t,)
        v = d[key]
        if not isinstance(v, want) or (isinstance(v, bool) and bool not in want):
            raise InputError(f"must be a {' or '.join(names.get(w, w.__name__) for w in want)}, got "
                             f"{type(v).__name__} {str(v)[:40]!r}", path, prefix + key)


# --- opening files -------------------------------------------------------------------
@contextlib.contextmanager
def open_h5(path: str | Path, formats: Iterable[str] | None = None) -> Iterator[h5py.File]:
    """Open an rcmact HDF5 file read-only, checking its format name and version."""
    path = Path(path)
    if not path.exists():
        raise InputError("file not found", path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise InputError(f"not a readable HDF5 file ({str(e).split(',')[0]})", path) from None
    with f:
        if formats is not None:
            formats = tuple(formats)
            fmt = attr_str(f.attrs.get(A_FORMAT, ""))
            if fmt not in formats:
                raise InputError(f"format is {fmt!r}, expected {' or '.join(map(repr, formats))}",
                                 path, A_FORMAT)
            ver = f.attrs.get(A_VERSION)
            ver = ver.item() if hasattr(ver, "item") else ver  # numpy scalar -> plain number
            if ver is None or int(ver) != FORMAT_VERSION:
                raise InputError(f"format_version {ver!r} is not supported (this rcmact reads "
                                 f"{FORMAT_VERSION})", path, A_VERSION)
        yield f


def list_h5(directory: str | Path, what: str = "episode files") -> list[Path]:
    """The .h5/.hdf5 files of a directory, sorted; a clear error if there are none."""
    directory = Path(directory)
    if not directory.exists():
        raise InputError("directory not found", directory)
    if directory.is_file():
        return [directory]
    files = sorted(p for p in directory.iterdir()
                   if p.suffix in (".h5", ".hdf5") and not p.name.startswith("."))
    if not files:
        raise InputError(f"no {what} (*.h5) in directory", directory)
    return files


def episode_id(f: h5py.File) -> str:
    return attr_str(f.attrs[A_EPISODE_ID])


def copy_attrs(src: h5py.AttributeManager, dst: h5py.AttributeManager,
               keys: Iterable[str]) -> None:
    for k in keys:
        if k in src:
            dst[k] = src[k]


def new_frames_dataset(g: h5py.Group, name: str, n: int, h: int, w: int) -> h5py.Dataset:
    """A (n, h, w, 3) uint8 frame dataset chunked one frame per chunk (fast whole-frame reads)."""
    return g.create_dataset(name, shape=(n, h, w, 3), dtype=np.uint8,
                            chunks=(1, h, w, 3) if n else None)


def camera_list(f: h5py.File, path: str | Path) -> list[str]:
    """The camera names of a synced/calibrated file's `cameras` attribute, checked."""
    try:
        cams = json.loads(attr_str(f.attrs[A_CAMERAS]))
    except (KeyError, json.JSONDecodeError):
        raise InputError("missing or not a JSON list", path, A_CAMERAS) from None
    if not isinstance(cams, list) or not all(isinstance(c, str) for c in cams):
        raise InputError("must be a JSON list of camera names", path, A_CAMERAS)
    return cams


# --- C0: the common frame ------------------------------------------------------------
def c0_record(ref: dict[int, np.ndarray], source: str, how: str) -> dict[str, Any]:
    """What calibration records about its C0: the fiducials, where they came from, how they were
    chosen, and `id`, a hash of the fiducials that later stages compare."""
    fids = [[int(i), [float(x) for x in ref[i]]] for i in sorted(ref)]
    return {"id": hashlib.sha256(json.dumps(fids).encode()).hexdigest()[:16], "source": source,
            "how": how, "fiducials": fids}


# --- phantom.json --------------------------------------------------------------------
def write_phantom(path: str | Path, fiducials: dict[int, np.ndarray], geometry: dict[str, Any]) -> None:
    """Write phantom.json: the fiducials in C0 (mm) and the phantom geometry they belong to."""
    write_json(path, {
        A_FORMAT: PHANTOM_FORMAT, A_VERSION: FORMAT_VERSION, A_LENGTH_UNIT: LENGTH_UNIT,
        "phantom_id": phantom_id(geometry),
        "fiducials": [{"id": int(i), "p": [float(x) for x in p]} for i, p in sorted(fiducials.items())],
        "geometry": geometry,
    })


def phantom_id(geometry: dict[str, Any]) -> str:
    """A short stable hash naming a phantom geometry (used to refuse mixing phantoms)."""
    blob = json.dumps(to_jsonable(geometry), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def phantom_id_of(files: Iterable[str | Path]) -> str | None:
    """The phantom_id the episode files record (/phantom attr), refused if they disagree."""
    found = None
    for p in files:
        with open_h5(p) as f:
            pid = attr_str(f[PHANTOM].attrs["phantom_id"]) if PHANTOM in f and "phantom_id" in f[PHANTOM].attrs else None
        if pid and found and pid != found[0]:
            raise InputError(f"recorded on phantom {pid}, {found[1]} on phantom {found[0]}: one data set "
                             "holds one phantom", p, "/phantom@phantom_id")
        if pid and not found:
            found = (pid, Path(p).name)
    return found[0] if found else None


def read_phantom(path: str | Path) -> dict[str, Any]:
    """Read phantom.json; returns the dict with `fiducials` as {id: (3,) array}."""
    d = read_json(path, "phantom file")
    if d.get(A_FORMAT) != PHANTOM_FORMAT:
        raise InputError(f"format is {d.get(A_FORMAT)!r}, expected {PHANTOM_FORMAT!r}", path, A_FORMAT)
    if d.get(A_VERSION) != FORMAT_VERSION:
        raise InputError(f"format_version {d.get(A_VERSION)!r} is not supported (this rcmact reads "
                         f"{FORMAT_VERSION})", path, A_VERSION)
    if d.get(A_LENGTH_UNIT) != LENGTH_UNIT:
        raise InputError(f"length unit {d.get(A_LENGTH_UNIT)!r} is not 'mm'", path, A_LENGTH_UNIT)
    if not isinstance(d.get("geometry"), dict) or d.get("phantom_id") != phantom_id(d["geometry"]):
        raise InputError("is not the hash of this file's geometry (a phantom_id names the geometry "
                         "it was computed from)", path, "phantom_id")
    try:
        fids = {int(r["id"]): np.asarray(r["p"], dtype=np.float64) for r in d["fiducials"]}
    except (KeyError, TypeError, ValueError):
        raise InputError("fiducials must be a list of {id, p: [x, y, z]}", path, "fiducials") from None
    if any(p.shape != (3,) or not np.isfinite(p).all() for p in fids.values()):
        raise InputError("every fiducial p must be 3 finite numbers", path, "fiducials")
    d["fiducials"] = fids
    return d


# --- synced / calibrated root attributes (added for the policy; the sync stage writes them) ---
A_RATE_HZ = "rate_hz"  # float: rows per second of the synced grid
A_MEASURED_RATE_HZ = "measured_rate_hz"  # float: 1 / median row interval as recorded (diagnostic)
A_RESAMPLED = "resampled"  # bool: rows were resampled onto a uniform grid
A_CAMERAS = "cameras"  # JSON list of camera names, e.g. '["left", "right"]'
A_TASK_START = "task_start_index"  # int: first row after the last fiducial touch (default 0)

# --- rollout runtime records (rcmact simulate rollout; docs/formats.md "Rollouts") ---
RUNTIME_SAFETY = "runtime/safety"  # group: every safety-filter intervention of a trial
RUNTIME_TRANSFORM = "runtime/transform"  # group: the online robot/eye estimate per target, with the truth
TRUTH_CLEARANCE = "truth/floor_clearance"  # (T,) mm: lowest tool point above the retina plane
