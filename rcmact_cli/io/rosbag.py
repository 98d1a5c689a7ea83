"""Convert one ROS1 .bag, ROS2 bag folder or .mcap file into an rcmact-raw HDF5 episode.

No ROS install is needed: `rosbags` reads the bag and its stored message definitions.
Which topics and fields become which raw streams is a topic map (topicmap.py,
docs/rosbags.md). Times are the messages' `header.stamp`, never the bag's record
time: the recorder's clock adds transport latency and queueing, the stamp is when the
sensor sampled (the raw format's streams are "not time-aligned", each on its own clock).

Memory: camera frames are streamed into resizable, one-frame-chunked datasets as
they are read, so a long bag never holds more than one frame. Scalar streams (state,
command, theta/gripper sources; ~40 bytes a sample) are held until the end, because
the zero-order hold that joins them needs every stamp of each.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import h5py
import numpy as np

from rcmact_cli.core.config import ProgressFn, progress_or_default, to_jsonable
from rcmact_cli.core.errors import InputError
from rcmact_cli.core.formats import (
    A_ENCODING, A_EPISODE_ID, A_K, A_LENGTH_UNIT, A_MOTION_SCALE, A_P, A_SOURCE, CAMERA, COMMAND,
    FID_IDS, FID_P, FID_T, FRAMES, LENGTH_UNIT, PHANTOM_REF, PROPRIO, Q, Q_DIM, RAW_FORMAT, T_NS,
    Provenance, create_h5, input_record,
)
from rcmact_cli.io.topicmap import (
    IMAGE, JOINT_STATE, POINT_STAMPED, CameraMap, FiducialMap, ScalarSource, StreamMap, TopicMap,
    load_topic_map,
)

__all__ = ["is_bag", "TopicMap", "load_topic_map", "bag_to_raw"]

STAGE = "rosbag"
_GROW = 64  # frames datasets grow by this many rows at a time (one resize per 64 frames)
_PROGRESS_EVERY = 200  # messages between progress callbacks


def is_bag(path: Path) -> bool:
    """A ROS1 .bag file, a .mcap file, or a ROS2 bag folder (a directory holding metadata.yaml)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.is_file() and path.suffix in (".bag", ".mcap")


def _short(t: str) -> str:
    return t.replace("/msg/", "/")


# --- reading messages ----------------------------------------------------------------------
def stamp_ns(msg: Any, bag: Path, topic: str) -> int:
    """header.stamp in int64 ns; a zero stamp means the publisher never set it."""
    try:
        st = msg.header.stamp
        t = int(st.sec) * 1_000_000_000 + int(st.nanosec)
    except AttributeError:
        raise InputError("message has no header.stamp", bag, topic) from None
    if t == 0:
        raise InputError("header.stamp is missing (zero); rcmact needs the sensor's stamps, not "
                         "the bag's record time", bag, topic)
    return t


_STEP_RE = re.compile(r"([A-Za-z_]\w*)(?:\[(\d+)\])?")


def get_field(msg: Any, path: str, bag: Path, topic: str) -> float:
    """The scalar at a field path such as 'position[4]' or 'pose.position.x'."""
    obj = msg
    for step in path.split("."):
        m = _STEP_RE.fullmatch(step)
        name, idx = m.group(1), m.group(2)  # the map parser checked the syntax
        if not hasattr(obj, name):
            fields = [k for k in getattr(obj, "__dataclass_fields__", {}) if not k.startswith("__")]
            what = _short(getattr(obj, "__msgtype__", type(obj).__name__))
            raise InputError(f"field {path!r} does not exist: {what} has no {name!r}"
                             f" (fields: {', '.join(fields) or 'none'})", bag, topic)
        obj = getattr(obj, name)
        if idx is not None:
            i = int(idx)
            try:
                n = len(obj)
            except TypeError:
                raise InputError(f"field {path!r}: {name} is not an array", bag, topic) from None
            if i >= n:
                raise InputError(f"field {path!r} does not exist: {name} has {n} entries", bag,
                                 topic)
            obj = obj[i]
    try:
        return float(obj)
    except (TypeError, ValueError):
        raise InputError(f"field {path!r} is not a number ({type(obj).__name__})", bag,
                         topic) from None


class _Joints:
    """Resolve joint names to position[] indices, once per distinct name list."""

    def __init__(self, joints: tuple[str | int, ...], bag: Path, topic: str):
        self.joints, self.bag, self.topic = joints, bag, topic
        self._cache: dict[tuple[str, ...], list[int]] = {}

    def values(self, msg: Any) -> list[float]:
        names = tuple(msg.name)
        idx = self._cache.get(names)
        if idx is None:
            idx = []
            for j in self.joints:
                if isinstance(j, int):
                    idx.append(j)
                elif j in names:
                    idx.append(names.index(j))
                else:
                    raise InputError(f"joint {j!r} is not in JointState.name {list(names)}",
                                     self.bag, self.topic)
            self._cache[names] = idx
        pos = msg.position
        for j, i in zip(self.joints, idx):
            if i >= len(pos):
                raise InputError(f"joint {j!r}: JointState.position has {len(pos)} entries",
                                 self.bag, self.topic)
        return [float(pos[i]) for i in idx]


def twist_angle(q_xyzw: tuple[float, float, float, float],
                axis: tuple[float, float, float]) -> float:
    """Rotation angle (rad, in (-pi, pi]) of a unit quaternion about a unit axis (swing-twist)."""
    x, y, z, w = q_xyzw
    proj = x * axis[0] + y * axis[1] + z * axis[2]
    a = 2.0 * math.atan2(proj, w)
    return (a + math.pi) % (2 * math.pi) - math.pi if abs(a) > math.pi else a


class _Scalar:
    """Extract one scalar channel (theta / gripper) from a message."""

    def __init__(self, src: ScalarSource, bag: Path, topic: str):
        self.src, self.bag, self.topic = src, bag, topic
        self.joints = _Joints((src.joint,), bag, topic) if src.joint is not None else None

    def raw(self, msg: Any) -> float:
        s = self.src
        if self.joints is not None:
            return self.joints.values(msg)[0]
        if s.field is not None:
            return get_field(msg, s.field, self.bag, self.topic)
        o = msg.pose.orientation
        return twist_angle((o.x, o.y, o.z, o.w), s.axis)


@dataclass
class _Series:
    """A scalar time series in arrival order, with the strict-increase check."""

    topic: str
    bag: Path
    t: list[int] = field(default_factory=list)
    v: list[list[float]] = field(default_factory=list)

    def add_t(self, t: int) -> None:
        if self.t and t <= self.t[-1]:
            what = "repeats" if t == self.t[-1] else "goes backwards"
            raise InputError(f"header.stamp {what} at message {len(self.t)} ({t} ns after "
                             f"{self.t[-1]} ns); rcmact does not reorder streams", self.bag,
                             self.topic)
        self.t.append(t)


class _StreamReader:
    """proprio or command: x, y, z (+ same-topic theta/gripper) per message of the stream topic."""

    def __init__(self, sm: StreamMap, bag: Path):
        self.sm, self.bag = sm, bag
        self.series = _Series(sm.topic, bag)
        self.xyz = _Joints(sm.joints, bag, sm.topic) if sm.type == JOINT_STATE else None
        # Same-topic channels are read from each message; others come from their own topic.
        self.local = [(i, _Scalar(src, bag, sm.topic))
                      for i, src in ((3, sm.theta), (4, sm.gripper))
                      if src.topic is None and src.value is None]

    def __call__(self, msg: Any) -> None:
        self.series.add_t(stamp_ns(msg, self.bag, self.sm.topic))
        if self.xyz is not None:
            xyz = self.xyz.values(msg)
        else:
            p = msg.pose.position
            xyz = [float(p.x), float(p.y), float(p.z)]
        row = [v * self.sm.scale for v in xyz] + [math.nan, math.nan]
        for i, sc in self.local:
            row[i] = sc.raw(msg)
        self.series.v.append(row)


class _AuxReader:
    """theta or gripper from another topic, kept whole for the zero-order hold."""

    def __init__(self, src: ScalarSource, bag: Path):
        self.src, self.bag = src, bag
        self.series = _Series(src.topic, bag)
        self.scalar = _Scalar(src, bag, src.topic)

    def __call__(self, msg: Any) -> None:
        self.series.add_t(stamp_ns(msg, self.bag, self.src.topic))
        self.series.v.append([self.scalar.raw(msg)])


class _CameraWriter:
    """Stream one camera's frames into /camera/<name>/frames as they arrive."""

    def __init__(self, cm: CameraMap, group: h5py.Group, bag: Path):
        self.cm, self.g, self.bag = cm, group, bag
        self.series = _Series(cm.topic, bag)
        self.ds: h5py.Dataset | None = None
        self.n = 0
        self.encoding: str | None = None

    def __call__(self, msg: Any) -> None:
        self.series.add_t(stamp_ns(msg, self.bag, self.cm.topic))
        if self.cm.type == IMAGE:
            self._put_raw(image_to_rgb(msg, self.bag, self.cm.topic))
        else:
            self._put_encoded(np.asarray(msg.data, dtype=np.uint8), str(msg.format))

    def _reserve(self) -> None:
        if self.n >= self.ds.shape[0]:
            self.ds.resize(self.n + _GROW, axis=0)

    def _put_raw(self, img: np.ndarray) -> None:  # img (H, W, 3) uint8 RGB
        if self.ds is None:
            h, w = img.shape[:2]
            self.ds = self.g.create_dataset(FRAMES, shape=(0, h, w, 3), maxshape=(None, h, w, 3),
                                            dtype=np.uint8, chunks=(1, h, w, 3))
        elif img.shape != self.ds.shape[1:]:
            raise InputError(f"frame {self.n} is {img.shape[1]}x{img.shape[0]}, earlier frames "
                             f"{self.ds.shape[2]}x{self.ds.shape[1]}", self.bag, self.cm.topic)
        self._reserve()
        self.ds[self.n] = img
        self.n += 1

    def _put_encoded(self, data: np.ndarray, fmt: str) -> None:  # data (L,) uint8 JPEG/PNG bytes
        enc = sniff_encoding(data)
        if enc is None:
            raise InputError(f"frame {self.n} is neither JPEG nor PNG (format field {fmt!r})",
                             self.bag, self.cm.topic)
        if self.ds is None:
            self.encoding = enc
            # Filters cannot compress vlen payloads and fletcher32 is refused on them
            # (reference/data.md §4), so none are set.
            self.ds = self.g.create_dataset(FRAMES, shape=(0,), maxshape=(None,), chunks=(_GROW,),
                                            dtype=h5py.vlen_dtype(np.uint8))
            self.ds.attrs[A_ENCODING] = enc
        elif enc != self.encoding:
            raise InputError(f"frame {self.n} is {enc}, earlier frames {self.encoding}; one "
                             "encoding per camera", self.bag, self.cm.topic)
        self._reserve()
        self.ds[self.n] = data
        self.n += 1

    def finish(self) -> None:
        if self.ds is not None:
            self.ds.resize(self.n, axis=0)
        self.g.create_dataset(T_NS, data=np.asarray(self.series.t, dtype=np.int64))  # (M,)


def sniff_encoding(data: np.ndarray) -> str | None:
    """'jpeg' or 'png' from the magic bytes (the CompressedImage format string is free text)."""
    head = bytes(data[:8])
    if head[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if head == b"\x89PNG\r\n\x1a\n":
        return "png"
    return None


_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}


def image_to_rgb(msg: Any, bag: Path, topic: str) -> np.ndarray:
    """A sensor_msgs/Image as a (H, W, 3) uint8 RGB array, honouring the row stride `step`."""
    enc = str(msg.encoding).lower()
    c = _CHANNELS.get(enc)
    if c is None:
        raise InputError(f"image encoding {msg.encoding!r} is not supported (use "
                         f"{', '.join(_CHANNELS)})", bag, topic)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * c or data.size < h * step:
        raise InputError(f"image data ({data.size} bytes, step {step}) is too short for "
                         f"{w}x{h} {enc}", bag, topic)
    img = data[: h * step].reshape(h, step)[:, : w * c].reshape(h, w, c)  # (H, W, C)
    if enc == "bgr8":
        img = img[..., ::-1]
    elif enc == "mono8":
        img = np.repeat(img, 3, axis=2)
    elif enc == "rgba8":
        img = img[..., :3]
    elif enc == "bgra8":
        img = img[..., 2::-1]
    return np.ascontiguousarray(img)  # (H, W, 3)


class _InfoReader:
    """K from the first CameraInfo message (ROS1 field `K`, ROS2 field `k`)."""

    def __init__(self, topic: str, bag: Path):
        self.topic, self.bag = topic, bag
        self.K: np.ndarray | None = None

    def __call__(self, msg: Any) -> None:
        if self.K is None:
            k = getattr(msg, "k", None)
            if k is None:
                k = getattr(msg, "K", None)
            k = np.asarray(k, dtype=np.float64)
            if k.shape != (9,) or not np.isfinite(k).all() or k[0] <= 0 or k[4] <= 0:
                raise InputError(f"CameraInfo K is not a valid 3x3 intrinsic matrix: {k.tolist()}",
                                 self.bag, self.topic)
            self.K = k.reshape(3, 3)


_TRAILING_INT = re.compile(r"(\d+)\s*$")


class _FiducialReader:
    """One message per touched fiducial: the tip position, its stamp, its id."""

    def __init__(self, fm: FiducialMap, bag: Path):
        self.fm, self.bag = fm, bag
        self.t: list[int] = []
        self.p: list[list[float]] = []
        self.ids: list[int] = []

    def __call__(self, msg: Any) -> None:
        fm = self.fm
        self.t.append(stamp_ns(msg, self.bag, fm.topic))
        pt = msg.point if fm.type == POINT_STAMPED else msg.pose.position
        self.p.append([float(pt.x) * fm.scale, float(pt.y) * fm.scale, float(pt.z) * fm.scale])
        if fm.ids == "frame_id":
            m = _TRAILING_INT.search(str(msg.header.frame_id))
            if m is None:
                raise InputError(f"header.frame_id {msg.header.frame_id!r} ends in no fiducial id "
                                 "(ids = 'frame_id')", self.bag, fm.topic)
            self.ids.append(int(m.group(1)))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(self.t)
        if self.fm.ids == "frame_id":
            ids = self.ids
        elif self.fm.ids is None:
            ids = list(range(n))
        else:
            ids = list(self.fm.ids)
            if len(ids) != n:
                raise InputError(f"topic has {n} fiducial messages, the map lists {len(ids)} ids",
                                 self.bag, self.fm.topic)
        if len(set(ids)) != len(ids):
            raise InputError(f"fiducial ids repeat: {ids}", self.bag, self.fm.topic)
        return (np.asarray(ids, dtype=np.int64), np.asarray(self.p, dtype=np.float64).reshape(n, 3),
                np.asarray(self.t, dtype=np.int64))


# --- joining a stream -------------------------------------------------------------------
def zero_order_hold(t_src: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the latest source sample with stamp <= each t (-1 where none yet)."""
    return np.searchsorted(t_src, t, side="right") - 1  # (N,)


def _finish_stream(sr: _StreamReader, aux: dict[int, _AuxReader], bag: Path,
                   name: str) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns (N,), q (N, 5)) of a stream, theta/gripper joined by zero-order hold.

    Leading samples before the first message of a separate theta/gripper topic are dropped:
    holding a value that was never observed would invent state.
    """
    sm = sr.sm
    t = np.asarray(sr.series.t, dtype=np.int64)  # (N,)
    q = np.asarray(sr.series.v, dtype=np.float64).reshape(len(t), Q_DIM)  # (N, 5)
    keep = np.ones(len(t), dtype=bool)
    for i, src in ((3, sm.theta), (4, sm.gripper)):
        if src.value is not None:
            q[:, i] = src.value
            continue
        if src.topic is not None:
            series = aux[id(src)].series
            ts = np.asarray(series.t, dtype=np.int64)
            vs = np.asarray(series.v, dtype=np.float64).reshape(len(ts))
            if src.axis is not None:
                vs = np.unwrap(vs)
            idx = zero_order_hold(ts, t)
            keep &= idx >= 0
            q[:, i] = vs[np.maximum(idx, 0)]
        elif src.axis is not None:
            # The twist angle wraps at +-pi; the roll joint it stands for does not.
            q[:, i] = np.unwrap(q[:, i])
        q[:, i] = q[:, i] * src.scale + src.offset
    if not keep.any():
        raise InputError(f"no {name} sample has theta/gripper data at or before it (the separate "
                         "theta/gripper topics start after the stream ends)", bag, sm.topic)
    return t[keep], q[keep]


# --- the conversion ---------------------------------------------------------------------
def _typestore(tm: TopicMap, bag: Path):
    from rosbags.typesys import Stores, get_typestore

    name = tm.typestore or ("ros1_noetic" if bag.suffix == ".bag" else "ros2_humble")
    return get_typestore(Stores(name))


def _check_topics(reader: Any, tm: TopicMap, bag: Path) -> dict[str, list[Any]]:
    """Connections of every mapped topic; each must exist, with messages, of the expected type."""
    by_topic: dict[str, list[Any]] = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    out = {}
    for topic, want in tm.topics().items():
        conns = by_topic.get(topic)
        if not conns:
            have = ", ".join(sorted(by_topic)) or "none"
            raise InputError(f"mapped topic is not in the bag (bag topics: {have})", bag, topic)
        types = {c.msgtype for c in conns}
        if want and types != {want}:
            raise InputError(f"message type is {', '.join(sorted(map(_short, types)))}; the topic "
                             f"map expects {_short(want)}", bag, topic)
        if sum(c.msgcount for c in conns) == 0:
            raise InputError("mapped topic has no messages", bag, topic)
        out[topic] = conns
    return out


def bag_to_raw(bag: Path, topic_map: TopicMap, out: Path, episode_id: str | None = None,
               progress: ProgressFn | None = None) -> None:
    """Convert one bag into an rcmact-raw HDF5 file at `out` (written atomically)."""
    from rosbags.highlevel import AnyReader, AnyReaderError

    bag, out = Path(bag), Path(out)
    report = progress_or_default(progress)
    if not bag.exists():
        raise InputError("bag not found", bag)
    if not is_bag(bag):
        raise InputError("not a ROS bag (.bag file, .mcap file, or folder with metadata.yaml)", bag)
    tm = topic_map
    eid = episode_id or (bag.name if bag.is_dir() else bag.stem)
    prov = Provenance(format=RAW_FORMAT, stage=STAGE, inputs=[input_record(bag)],
                      config={"topic_map": to_jsonable(tm), "episode_id": eid})
    try:
        reader = AnyReader([bag], default_typestore=_typestore(tm, bag))
        reader.open()
    except (AnyReaderError, OSError, ValueError) as e:
        raise InputError(f"cannot read bag: {e}", bag) from None
    try:
        conns = _check_topics(reader, tm, bag)
        with create_h5(out, prov) as f:
            f.attrs[A_EPISODE_ID] = eid
            f.attrs[A_LENGTH_UNIT] = LENGTH_UNIT
            f.attrs[A_SOURCE] = f"rosbag:{bag.name}"
            if tm.motion_scale is not None:
                f.attrs[A_MOTION_SCALE] = tm.motion_scale
            _convert(reader, conns, tm, bag, f, report)
    finally:
        reader.close()


def _convert(reader: Any, conns: dict[str, list[Any]], tm: TopicMap, bag: Path, f: h5py.File,
             report: ProgressFn) -> None:
    handlers: dict[str, list[Callable[[Any], None]]] = {}

    def on(topic: str, h: Callable[[Any], None]) -> None:
        handlers.setdefault(topic, []).append(h)

    streams: dict[str, _StreamReader] = {}
    # One reader per separate-topic channel: theta and gripper may be two joints of one topic.
    aux: dict[int, _AuxReader] = {}
    for name, sm in ((PROPRIO, tm.proprio), (COMMAND, tm.command)):
        if sm is None:
            continue
        streams[name] = sr = _StreamReader(sm, bag)
        on(sm.topic, sr)
        for src in (sm.theta, sm.gripper):
            if src.topic is not None:
                aux[id(src)] = ar = _AuxReader(src, bag)
                on(src.topic, ar)
    cams: dict[str, _CameraWriter] = {}
    infos: dict[str, _InfoReader] = {}
    for name, cm in tm.cameras.items():
        cams[name] = cw = _CameraWriter(cm, f.create_group(f"{CAMERA}/{name}"), bag)
        on(cm.topic, cw)
        if cm.info_topic:
            infos[name] = ir = _InfoReader(cm.info_topic, bag)
            on(cm.info_topic, ir)
    fid = None
    if tm.fiducials is not None and tm.fiducials.topic:
        fid = _FiducialReader(tm.fiducials, bag)
        on(tm.fiducials.topic, fid)

    selected = [c for cs in conns.values() for c in cs]
    total = sum(c.msgcount for c in selected)
    done = 0
    report("reading bag", 0, total)
    for conn, _record_t, raw in reader.messages(connections=selected):
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except Exception as e:  # noqa: BLE001 - any decoding failure is a bad bag
            raise InputError(f"cannot decode message {done}: {e}", bag, conn.topic) from None
        for h in handlers[conn.topic]:
            h(msg)
        done += 1
        if done % _PROGRESS_EVERY == 0:
            report("reading bag", done, total)
    report("reading bag", total, total)

    for cw in cams.values():
        cw.finish()
    for name, ir in infos.items():
        f[f"{CAMERA}/{name}"].attrs[A_K] = ir.K
    for name, cm in tm.cameras.items():
        if cm.K is not None:
            f[f"{CAMERA}/{name}"].attrs[A_K] = np.asarray(cm.K, dtype=np.float64)  # (3, 3)
        if cm.P is not None:
            f[f"{CAMERA}/{name}"].attrs[A_P] = np.asarray(cm.P, dtype=np.float64)  # (3, 4)

    first_t = None
    for name, sr in streams.items():
        t, q = _finish_stream(sr, aux, bag, name)
        g = f.create_group(name)
        g.create_dataset(T_NS, data=t)  # (N,)
        g.create_dataset(Q, data=q)  # (N, 5)
        if name == PROPRIO:
            first_t = int(t[0])

    fm = tm.fiducials
    if fm is not None:
        if fid is not None:
            ids, p, t_f = fid.arrays()
        else:
            n = len(fm.p)
            ids = np.asarray(fm.ids if fm.ids is not None else range(n), dtype=np.int64)
            p = np.asarray(fm.p, dtype=np.float64) * fm.scale
            # Listed touches carry no stamps of their own; they happen at episode start.
            t_f = np.asarray(fm.t_ns if fm.t_ns is not None else [first_t] * n, dtype=np.int64)
        f.create_dataset(FID_IDS, data=ids)  # (K,)
        f.create_dataset(FID_P, data=p)  # (K, 3) mm, robot frame
        f.create_dataset(FID_T, data=t_f)  # (K,)
        if fm.reference is not None:
            ref = np.asarray(fm.reference, dtype=np.float64)  # (K, 3) mm, C0
            if len(ref) != len(ids):
                raise InputError(f"{len(ref)} reference points for {len(ids)} fiducials", bag,
                                 "fiducials.reference")
            f.create_dataset(PHANTOM_REF, data=ref)
