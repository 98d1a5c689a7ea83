"""Validation of the raw recording layout (rcmact-raw, and rcmact-episode which keeps it).

`validate_raw` checks every field the contract in docs/formats.md names and returns the
per-stream statistics ingest puts in the manifest. It reads large datasets in blocks, so
memory stays bounded whatever the episode size. Every failure is an InputError naming the
file and the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.images import JPEG_MAGIC, PNG_MAGIC, frames_encoding

BLOCK = 4096  # rows per read when scanning big datasets


@dataclass
class StreamStats:
    count: int
    start_ns: int
    end_ns: int
    rate_hz: float
    jitter_ms: float  # std of the sample interval
    gaps: int  # intervals > 1.5x the median: dropped samples

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9


@dataclass
class RawInfo:
    episode_id: str
    streams: dict[str, StreamStats]
    image_size: dict[str, tuple[int, int] | None]  # (W, H); None when encoded (not decoded here)
    encoding: dict[str, str | None]
    n_fiducials: int
    overlap_s: float
    problems: list[str] = field(default_factory=list)  # warnings that do not reject the file


def _need(f: h5py.File, key: str, path: Path) -> h5py.Dataset:
    if key not in f:
        raise InputError("missing", path, "/" + key)
    obj = f[key]
    if not isinstance(obj, h5py.Dataset):
        raise InputError("is a group, expected a dataset", path, "/" + key)
    return obj


def check_stamps(t: np.ndarray, path: Path, key: str) -> None:
    """int64, 1-D, at least 2, strictly increasing."""
    if t.ndim != 1:
        raise InputError(f"shape {t.shape}, expected (N,)", path, "/" + key)
    if not np.issubdtype(t.dtype, np.integer):
        raise InputError(f"dtype {t.dtype}, expected int64 nanoseconds", path, "/" + key)
    if len(t) < 2:
        raise InputError(f"{len(t)} samples, need at least 2", path, "/" + key)
    dt = np.diff(t.astype(np.int64))
    if (dt == 0).any():
        i = int(np.argmax(dt == 0)) + 1
        raise InputError(f"duplicate timestamp at index {i}", path, "/" + key)
    if (dt < 0).any():
        i = int(np.argmax(dt < 0)) + 1
        raise InputError(f"timestamps go backwards at index {i}", path, "/" + key)


def stream_stats(t: np.ndarray) -> StreamStats:
    dt = np.diff(t.astype(np.int64)).astype(np.float64)
    med = float(np.median(dt))
    return StreamStats(count=len(t), start_ns=int(t[0]), end_ns=int(t[-1]),
                       rate_hz=1e9 / med, jitter_ms=float(dt.std() / 1e6),
                       gaps=int((dt > 1.5 * med).sum()))


def check_finite(ds: h5py.Dataset, path: Path, key: str, shape_tail: tuple[int, ...]) -> None:
    if ds.ndim != 1 + len(shape_tail) or ds.shape[1:] != shape_tail:
        want = "(N, " + ", ".join(map(str, shape_tail)) + ")" if shape_tail else "(N,)"
        raise InputError(f"shape {ds.shape}, expected {want}", path, "/" + key)
    if not np.issubdtype(ds.dtype, np.floating):
        raise InputError(f"dtype {ds.dtype}, expected float64", path, "/" + key)
    for s in range(0, ds.shape[0], BLOCK):
        block = ds[s:s + BLOCK]
        bad = ~np.isfinite(block)
        if bad.any():
            row = s + int(np.argwhere(bad)[0][0])
            raise InputError(f"NaN or inf at row {row}", path, "/" + key)


def _timed_stream(f: h5py.File, group: str, path: Path, tail: tuple[int, ...]) -> np.ndarray:
    t = _need(f, f"{group}/{F.T_NS}", path)[()]
    check_stamps(t, path, f"{group}/{F.T_NS}")
    q = _need(f, f"{group}/{F.Q}", path)
    if q.shape[:1] != t.shape:
        raise InputError(f"{q.shape[0] if q.ndim else 0} rows but {group}/t_ns has {len(t)}",
                         path, f"/{group}/{F.Q}")
    check_finite(q, path, f"{group}/{F.Q}", tail)
    return t


def _check_frames(f: h5py.File, cam: str, path: Path, n: int) -> tuple[str | None, tuple | None]:
    key = F.camera_key(cam, F.FRAMES)
    ds = _need(f, key, path)
    enc = frames_encoding(ds)
    if ds.shape[0] != n:
        raise InputError(f"{ds.shape[0]} frames but t_ns has {n}", path, "/" + key)
    if enc is None:
        if ds.dtype.kind == "O" or h5py.check_vlen_dtype(ds.dtype) is not None:
            raise InputError("encoded frames need attr encoding='jpeg'|'png'", path, "/" + key)
        if ds.ndim != 4 or ds.shape[3] != 3:
            raise InputError(f"shape {ds.shape}, expected (M, H, W, 3)", path, "/" + key)
        if ds.dtype != np.uint8:
            raise InputError(f"dtype {ds.dtype}, expected uint8", path, "/" + key)
        return None, (int(ds.shape[2]), int(ds.shape[1]))
    if enc not in F.ENCODINGS:
        raise InputError(f"encoding {enc!r}, expected 'jpeg' or 'png'", path, "/" + key)
    if h5py.check_vlen_dtype(ds.dtype) != np.dtype(np.uint8) or ds.ndim != 1:
        raise InputError(f"encoded frames must be a (M,) vlen uint8 dataset, got {ds.dtype} "
                         f"{ds.shape}", path, "/" + key)
    magic = JPEG_MAGIC if enc == "jpeg" else PNG_MAGIC
    for s in range(0, n, 256):
        for j, buf in enumerate(ds[s:s + 256]):
            if bytes(buf[:len(magic)]) != magic:
                raise InputError(f"frame {s + j} is not a {enc.upper()} image", path, "/" + key)
    return enc, None


def validate_raw(f: h5py.File, path: str | Path) -> RawInfo:
    """Check an open raw file against the contract; return its stream statistics."""
    path = Path(path)
    fmt = F.attr_str(f.attrs.get(F.A_FORMAT, ""))
    if fmt not in (F.RAW_FORMAT, F.EPISODE_FORMAT):
        raise InputError(f"format is {fmt!r}, expected {F.RAW_FORMAT!r}", path, F.A_FORMAT)
    ver = f.attrs.get(F.A_VERSION)
    ver = ver.item() if hasattr(ver, "item") else ver  # numpy scalar -> plain number
    if ver is None or int(ver) != F.FORMAT_VERSION:
        raise InputError(f"format_version {ver!r} is not supported", path, F.A_VERSION)
    if F.A_EPISODE_ID not in f.attrs or not F.attr_str(f.attrs[F.A_EPISODE_ID]).strip():
        raise InputError("missing root attribute", path, F.A_EPISODE_ID)
    unit = F.attr_str(f.attrs.get(F.A_LENGTH_UNIT, ""))
    if unit != F.LENGTH_UNIT:
        raise InputError(f"length unit is {unit!r}, only 'mm' is accepted", path, F.A_LENGTH_UNIT)
    if F.A_MOTION_SCALE in f.attrs:
        ms = f.attrs[F.A_MOTION_SCALE]
        if not np.isscalar(ms) or not np.isfinite(float(ms)) or float(ms) <= 0:
            raise InputError(f"must be a positive number, got {ms!r}", path, F.A_MOTION_SCALE)

    streams = {"proprio": stream_stats(_timed_stream(f, F.PROPRIO, path, (F.Q_DIM,)))}
    if F.COMMAND in f:
        streams["command"] = stream_stats(_timed_stream(f, F.COMMAND, path, (F.Q_DIM,)))
    sizes, encs = {}, {}
    for cam in F.CAMERAS:
        key = F.camera_key(cam, F.T_NS)
        t = _need(f, key, path)[()]
        check_stamps(t, path, key)
        encs[cam], sizes[cam] = _check_frames(f, cam, path, len(t))
        kk = f"{F.CAMERA}/{cam}"
        for attr, shape in ((F.A_K, (3, 3)), (F.A_P, (3, 4))):
            if attr in f[kk].attrs:
                m = np.asarray(f[kk].attrs[attr])
                if m.shape != shape or not np.issubdtype(m.dtype, np.number) or not np.isfinite(m).all():
                    raise InputError(f"{m.dtype} {m.shape}, expected finite {shape} numbers",
                                     path, f"/{kk}@{attr}")
        streams[cam] = stream_stats(t)

    ids = _need(f, F.FID_IDS, path)
    if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer) or len(ids) == 0:
        raise InputError(f"expected (K,) integers with K >= 1, got {ids.dtype} {ids.shape}",
                         path, "/" + F.FID_IDS)
    k = len(ids)
    if len(set(ids[()].tolist())) != k:
        raise InputError("fiducial ids repeat", path, "/" + F.FID_IDS)
    p = _need(f, F.FID_P, path)
    if p.shape[0] != k:
        raise InputError(f"{p.shape[0]} rows but {k} ids", path, "/" + F.FID_P)
    check_finite(p, path, F.FID_P, (3,))
    ft = _need(f, F.FID_T, path)
    if ft.shape != (k,) or not np.issubdtype(ft.dtype, np.integer):
        raise InputError(f"expected ({k},) int64, got {ft.dtype} {ft.shape}", path, "/" + F.FID_T)
    if F.PHANTOM_REF in f:
        ref = f[F.PHANTOM_REF]
        if ref.shape[0] != k:
            raise InputError(f"{ref.shape[0]} rows but {k} fiducial ids", path, "/" + F.PHANTOM_REF)
        check_finite(ref, path, F.PHANTOM_REF, (3,))

    timed = [streams[s] for s in ("proprio", *F.CAMERAS)]
    lo, hi = max(s.start_ns for s in timed), min(s.end_ns for s in timed)
    if hi <= lo:
        raise InputError("proprio and camera streams never overlap in time", path,
                         "/proprio/t_ns, /camera/*/t_ns")
    problems = [f"{name}: {s.gaps} dropped samples" for name, s in streams.items() if s.gaps]
    return RawInfo(episode_id=F.attr_str(f.attrs[F.A_EPISODE_ID]), streams=streams,
                   image_size=sizes, encoding=encs, n_fiducials=k, overlap_s=(hi - lo) / 1e9,
                   problems=problems)
