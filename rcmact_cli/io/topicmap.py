"""The topic map: a small TOML file saying which bag topics and fields make an rcmact-raw episode.

The schema is documented, with a complete example, in docs/rosbags.md. Parsing is strict:
an unknown key, a wrong type or a missing required key is an InputError naming the
file and the dotted key (e.g. `proprio.theta.axis`), so a typo never silently drops a stream.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rcmact_cli.core.errors import InputError
from rcmact_cli.core.formats import CAMERAS

# Message types the converter understands, in ROS2 spelling (rosbags normalises ROS1 names to it).
JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POINT_STAMPED = "geometry_msgs/msg/PointStamped"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"

STREAM_TYPES = (JOINT_STATE, POSE_STAMPED)  # proprio / command position sources
CAMERA_TYPES = (IMAGE, COMPRESSED_IMAGE)
FIDUCIAL_TYPES = (POINT_STAMPED, POSE_STAMPED)
TYPESTORES = ("ros1_noetic", "ros2_foxy", "ros2_galactic", "ros2_humble", "ros2_iron",
              "ros2_jazzy", "ros2_kilted")

# A field path: dotted names, each optionally indexed, e.g. `pose.position.x`, `position[4]`.
_FIELD_RE = re.compile(r"^[A-Za-z_]\w*(\[\d+\])?(\.[A-Za-z_]\w*(\[\d+\])?)*$")


def normalize_msgtype(name: str) -> str:
    """'sensor_msgs/JointState' (ROS1 style) -> 'sensor_msgs/msg/JointState' (ROS2 style)."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


@dataclass(frozen=True)
class ScalarSource:
    """Where one scalar channel (theta or gripper) comes from; value = raw * scale + offset.

    Exactly one of `joint`, `field`, `axis`, `value` is set. With no `topic`, the channel is read
    from the stream's own topic, at the same message; with a `topic`, it is sampled onto the
    stream's stamps by zero-order hold (the latest message with stamp <= t).
    """

    topic: str | None = None  # another topic to read the channel from (None: the stream's topic)
    type: str | None = None  # that topic's message type (ROS2 spelling)
    joint: str | int | None = None  # JointState joint name, or 0-based index into position[]
    field: str | None = None  # field path into the message, e.g. 'position[4]'
    axis: tuple[float, float, float] | None = None  # PoseStamped: rotation angle about this axis
    value: float | None = None  # a constant (the rig has no such channel)
    scale: float = 1.0  # multiply the raw value by this (e.g. deg -> rad: 0.0174533)
    offset: float = 0.0  # then add this


@dataclass(frozen=True)
class StreamMap:
    """A state stream (proprio or command): x, y, z from one topic; theta, gripper from sources."""

    topic: str  # topic giving x, y, z; its header stamps are the stream's t_ns
    type: str  # JointState or PoseStamped (ROS2 spelling)
    theta: ScalarSource  # instrument roll, rad after scale/offset
    gripper: ScalarSource  # 0 = open .. 1 = closed after scale/offset
    joints: tuple[str | int, ...] = ()  # JointState: joints (names or indices) giving x, y, z
    scale: float = 1.0  # multiply x, y, z by this to get mm (m -> mm: 1000)


@dataclass(frozen=True)
class CameraMap:
    """One camera: an Image or CompressedImage topic, and optional intrinsics."""

    topic: str  # image topic; header stamps are the camera's t_ns
    type: str  # Image (rgb8 | bgr8 | mono8 | rgba8 | bgra8) or CompressedImage (jpeg | png)
    K: tuple[tuple[float, ...], ...] | None = None  # 3x3 intrinsics, given in the map
    info_topic: str | None = None  # CameraInfo topic; K is taken from its first message
    P: tuple[tuple[float, ...], ...] | None = None  # 3x4 camera matrix, C0 mm to pixels, given in the map


@dataclass(frozen=True)
class FiducialMap:
    """The fiducial touches: from a topic, or listed in the map."""

    topic: str | None = None  # PointStamped / PoseStamped topic, one message per touched fiducial
    type: str | None = None  # its message type (ROS2 spelling)
    ids: str | tuple[int, ...] | None = None  # 'frame_id' (trailing integer of header.frame_id),
    #   or a list (message i -> ids[i]); None -> 0, 1, 2, ... in message order
    scale: float = 1.0  # multiply positions by this to get mm
    p: tuple[tuple[float, float, float], ...] | None = None  # listed tips (robot frame, x scale)
    t_ns: tuple[int, ...] | None = None  # listed touch times; None -> first proprio stamp
    reference: tuple[tuple[float, float, float], ...] | None = None  # C0 fiducials (mm), same order


@dataclass(frozen=True)
class TopicMap:
    """A parsed, validated topic map (see docs/rosbags.md)."""

    proprio: StreamMap  # measured state, ~60 Hz
    cameras: dict[str, CameraMap]  # 'left' and 'right'
    fiducials: FiducialMap  # fiducial touches at episode start
    command: StreamMap | None = None  # targets sent to the controller, optional
    typestore: str | None = None  # message definitions for bags that store none (None: by bag kind)
    motion_scale: float | None = None  # written as the raw file's motion_scale attr
    path: str = ""  # the TOML file this came from (for error messages)

    def topics(self) -> dict[str, str]:
        """Every topic the map reads -> its expected message type (ROS2 spelling)."""
        out: dict[str, str] = {}
        for topic, mtype in _all_topic_uses(self):
            if not out.get(topic):
                out[topic] = mtype
        return out


# --- parsing -------------------------------------------------------------------------------
class _Table:
    """A TOML table being consumed key by key, so leftovers can be reported as unknown."""

    def __init__(self, data: Any, where: str, path: Path, keys: tuple[str, ...]):
        self.path, self.where = path, where
        if not isinstance(data, dict):
            raise InputError(f"must be a table, got {_tname(data)}", path, where)
        self.data = dict(data)
        # Unknown keys first: a typo'd key should be reported as such, not as a missing one.
        unknown = sorted(set(self.data) - set(keys))
        if unknown:
            raise self.err(unknown[0], f"unknown key (known here: {', '.join(keys)}; see "
                                       "docs/rosbags.md)")

    def key(self, k: str) -> str:
        return f"{self.where}.{k}" if self.where else k

    def err(self, k: str, reason: str) -> InputError:
        return InputError(reason, self.path, self.key(k))

    def pop(self, k: str, kind: type | tuple[type, ...], required: bool = False) -> Any:
        if k not in self.data:
            if required:
                raise self.err(k, "required key is missing")
            return None
        v = self.data.pop(k)
        kinds = kind if isinstance(kind, tuple) else (kind,)
        # TOML booleans are ints in Python; never accept one where a number is meant.
        if isinstance(v, bool) and bool not in kinds:
            raise self.err(k, f"expected {_kinds(kinds)}, got a boolean")
        if not isinstance(v, kinds):
            raise self.err(k, f"expected {_kinds(kinds)}, got {_tname(v)}")
        return v

    def number(self, k: str, default: float | None = None, positive: bool = False) -> float | None:
        v = self.pop(k, (int, float))
        if v is None:
            return default
        v = float(v)
        if not math.isfinite(v) or (positive and v <= 0):
            raise self.err(k, f"must be a {'positive ' if positive else ''}finite number, got {v}")
        return v

    def topic(self, k: str, required: bool = True) -> str | None:
        v = self.pop(k, str, required)
        if v is not None and not v.strip():
            raise self.err(k, "topic must not be empty")
        return v

    def msgtype(self, k: str, allowed: tuple[str, ...], required: bool = True) -> str | None:
        v = self.pop(k, str, required)
        if v is None:
            return None
        t = normalize_msgtype(v)
        if t not in allowed:
            raise self.err(k, f"message type {v!r} is not supported here (use "
                              f"{' or '.join(_short(a) for a in allowed)})")
        return t

    def done(self) -> None:
        if self.data:
            k = sorted(self.data)[0]
            raise self.err(k, "unknown key (see docs/rosbags.md for the topic-map schema)")


def _tname(v: Any) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean",
            int: "an integer", float: "a number"}.get(type(v), type(v).__name__)


def _kinds(kinds: tuple[type, ...]) -> str:
    names = {int: "an integer", float: "a number", str: "a string", list: "an array",
             dict: "a table", bool: "a boolean"}
    if set(kinds) == {int, float}:
        return "a number"
    return " or ".join(names.get(k, k.__name__) for k in kinds)


def _short(t: str) -> str:
    return t.replace("/msg/", "/")


def _joint(v: Any, t: _Table, k: str) -> str | int:
    if isinstance(v, bool) or not isinstance(v, (str, int)):
        raise t.err(k, f"a joint is a name or a 0-based index, got {_tname(v)}")
    if isinstance(v, int) and v < 0:
        raise t.err(k, f"joint index must be >= 0, got {v}")
    return v


def _vec(v: Any, t: _Table, k: str, n: int = 3) -> tuple[float, ...]:
    if (not isinstance(v, list) or len(v) != n
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        raise t.err(k, f"expected an array of {n} numbers")
    out = tuple(float(x) for x in v)
    if not all(math.isfinite(x) for x in out):
        raise t.err(k, f"expected {n} finite numbers")
    return out


def _points(v: Any, t: _Table, k: str) -> tuple[tuple[float, float, float], ...]:
    if not isinstance(v, list) or not v:
        raise t.err(k, "expected a non-empty array of [x, y, z] arrays")
    return tuple(_vec(p, t, f"{k}[{i}]") for i, p in enumerate(v))


def _scalar_source(data: Any, where: str, path: Path, stream_type: str) -> ScalarSource:
    """Parse theta/gripper: a joint name/index shorthand, or a table."""
    if isinstance(data, (str, int)) and not isinstance(data, bool):
        data = {"joint": data}
    t = _Table(data, where, path,
               ("topic", "type", "joint", "field", "axis", "value", "scale", "offset"))
    topic = t.topic("topic", required=False)
    joint = t.data.pop("joint", None)
    if joint is not None:
        joint = _joint(joint, t, "joint")
    field = t.pop("field", str)
    if field is not None and not _FIELD_RE.match(field):
        raise t.err("field", f"not a field path (like 'position[4]' or 'pose.position.x'): "
                             f"{field!r}")
    axis = t.data.pop("axis", None)
    if axis is not None:
        axis = _vec(axis, t, "axis")
        n = math.sqrt(sum(a * a for a in axis))
        if n < 1e-9:
            raise t.err("axis", "axis must not be zero")
        axis = tuple(a / n for a in axis)
    value = t.number("value")
    chosen = [k for k, v in (("joint", joint), ("field", field), ("axis", axis), ("value", value))
              if v is not None]
    if len(chosen) != 1:
        raise InputError("give exactly one of joint, field, axis, value"
                         + (f" (got {', '.join(chosen)})" if chosen else ""), path, where)
    if value is not None and topic is not None:
        raise t.err("topic", "a constant `value` reads no topic")
    # The message type the channel's values come from: the stream's own, or the named topic's.
    if topic is not None:
        default = JOINT_STATE if joint is not None else POSE_STAMPED if axis is not None else None
        allowed = {"joint": (JOINT_STATE,), "axis": (POSE_STAMPED,)}.get(
            chosen[0], (JOINT_STATE, POSE_STAMPED, POINT_STAMPED))
        mtype = t.msgtype("type", allowed, required=default is None) or default
    else:
        if "type" in t.data:
            raise t.err("type", "`type` belongs with `topic` (without one the stream's topic "
                                "is used)")
        mtype = None
        src_type = stream_type
        if joint is not None and src_type != JOINT_STATE:
            raise t.err("joint", f"the stream topic is {_short(src_type)}, which has no joints; "
                                 "name a JointState `topic`")
        if axis is not None and src_type != POSE_STAMPED:
            raise t.err("axis", f"the stream topic is {_short(src_type)}, which has no "
                                f"orientation; "
                                "name a PoseStamped `topic`")
    src = ScalarSource(topic=topic, type=mtype, joint=joint, field=field, axis=axis, value=value,
                       scale=t.number("scale", 1.0), offset=t.number("offset", 0.0))
    t.done()
    return src


def _stream(data: Any, where: str, path: Path) -> StreamMap:
    t = _Table(data, where, path, ("topic", "type", "joints", "scale", "theta", "gripper"))
    topic = t.topic("topic")
    mtype = t.msgtype("type", STREAM_TYPES)
    joints_raw = t.pop("joints", list)
    joints: tuple[str | int, ...] = ()
    theta_raw, gripper_raw = t.data.pop("theta", None), t.data.pop("gripper", None)
    if mtype == JOINT_STATE:
        if joints_raw is None:
            raise t.err("joints", "required for a JointState topic: the joints giving x, y, z"
                                  "[, theta, gripper]")
        if len(joints_raw) not in (3, 4, 5):
            raise t.err("joints", f"expected 3 to 5 joints (x, y, z[, theta, gripper]), got "
                                  f"{len(joints_raw)}")
        joints = tuple(_joint(j, t, f"joints[{i}]") for i, j in enumerate(joints_raw))
        for i, (name, raw) in enumerate((("theta", theta_raw), ("gripper", gripper_raw)), start=3):
            if len(joints) > i:
                if raw is not None:
                    raise t.err(name, f"given twice: as joints[{i}] and as `{name}`")
                if name == "theta":
                    theta_raw = {"joint": joints[i]}
                else:
                    gripper_raw = {"joint": joints[i]}
        joints = joints[:3]
    elif joints_raw is not None:
        raise t.err("joints", f"only a JointState topic has joints (this one is {_short(mtype)})")
    for name, raw in (("theta", theta_raw), ("gripper", gripper_raw)):
        if raw is None:
            raise t.err(name, "required: where the value comes from (a joint, a field, an axis, or "
                              "a constant `value`)")
    theta = _scalar_source(theta_raw, t.key("theta"), path, mtype)
    gripper = _scalar_source(gripper_raw, t.key("gripper"), path, mtype)
    if gripper.axis is not None:
        raise InputError("gripper cannot come from an orientation axis", path, t.key("gripper"))
    s = StreamMap(topic=topic, type=mtype, joints=joints, theta=theta, gripper=gripper,
                  scale=t.number("scale", 1.0, positive=True))
    t.done()
    return s


def _camera(data: Any, where: str, path: Path) -> CameraMap:
    t = _Table(data, where, path, ("topic", "type", "K", "P", "info_topic"))
    topic = t.topic("topic")
    mtype = t.msgtype("type", CAMERA_TYPES)
    k_raw = t.pop("K", list)
    K = None
    if k_raw is not None:
        if len(k_raw) != 3:
            raise t.err("K", "expected a 3x3 array [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
        K = tuple(_vec(r, t, f"K[{i}]") for i, r in enumerate(k_raw))
    p_raw = t.pop("P", list)
    P = None
    if p_raw is not None:
        if len(p_raw) != 3:
            raise t.err("P", "expected a 3x4 array: C0 mm to pixels, from the microscope's calibration")
        P = tuple(_vec(r, t, f"P[{i}]", 4) for i, r in enumerate(p_raw))
    info = t.topic("info_topic", required=False)
    if K is not None and info is not None:
        raise t.err("info_topic", "give K or info_topic, not both")
    cam = CameraMap(topic=topic, type=mtype, K=K, info_topic=info, P=P)
    t.done()
    return cam


def _fiducials(data: Any, where: str, path: Path) -> FiducialMap:
    t = _Table(data, where, path,
               ("topic", "type", "ids", "scale", "p", "t_ns", "reference"))
    topic = t.topic("topic", required=False)
    mtype = t.msgtype("type", FIDUCIAL_TYPES, required=topic is not None)
    ids_raw = t.data.pop("ids", None)
    ids: str | tuple[int, ...] | None = None
    if isinstance(ids_raw, str):
        if ids_raw != "frame_id":
            raise t.err("ids", f"expected 'frame_id' or an array of integers, got {ids_raw!r}")
        ids = ids_raw
    elif isinstance(ids_raw, list):
        if not all(isinstance(i, int) and not isinstance(i, bool) for i in ids_raw):
            raise t.err("ids", "expected an array of integers")
        if len(set(ids_raw)) != len(ids_raw):
            raise t.err("ids", f"ids repeat: {ids_raw}")
        ids = tuple(ids_raw)
    elif ids_raw is not None:
        raise t.err("ids", f"expected 'frame_id' or an array of integers, got {_tname(ids_raw)}")
    p_raw = t.data.pop("p", None)
    p = None if p_raw is None else _points(p_raw, t, "p")
    t_raw = t.pop("t_ns", list)
    t_ns = None
    if t_raw is not None:
        if not all(isinstance(x, int) and not isinstance(x, bool) for x in t_raw):
            raise t.err("t_ns", "expected an array of integers (ns)")
        t_ns = tuple(t_raw)
    ref_raw = t.data.pop("reference", None)
    ref = None if ref_raw is None else _points(ref_raw, t, "reference")
    if (topic is None) == (p is None):
        raise InputError("give either `topic` (fiducials from the bag) or `p` (listed here)",
                         path, where)
    if p is not None:
        if ids == "frame_id":
            raise t.err("ids", "'frame_id' needs a `topic`; list the ids")
        if ids is not None and len(ids) != len(p):
            raise t.err("ids", f"{len(ids)} ids for {len(p)} points in `p`")
        if t_ns is not None and len(t_ns) != len(p):
            raise t.err("t_ns", f"{len(t_ns)} times for {len(p)} points in `p`")
    elif t_ns is not None:
        raise t.err("t_ns", "times come from the topic's header stamps")
    fm = FiducialMap(topic=topic, type=mtype, ids=ids, scale=t.number("scale", 1.0, positive=True),
                     p=p, t_ns=t_ns, reference=ref)
    if ref is not None and p is not None and len(ref) != len(p):
        raise t.err("reference", f"{len(ref)} reference points for {len(p)} points in `p`")
    t.done()
    return fm


def parse_topic_map(data: dict[str, Any], path: Path) -> TopicMap:
    """Validate a decoded TOML document into a TopicMap."""
    t = _Table(data, "", path, ("typestore", "motion_scale", "proprio", "command", "camera",
                                "fiducials"))
    typestore = t.pop("typestore", str)
    if typestore is not None and typestore not in TYPESTORES:
        raise t.err("typestore", f"unknown typestore {typestore!r} (one of "
                                 f"{', '.join(TYPESTORES)})")
    motion_scale = t.number("motion_scale", positive=True)
    proprio = _stream(t.pop("proprio", dict, required=True), "proprio", path)
    command_raw = t.pop("command", dict)
    command = None if command_raw is None else _stream(command_raw, "command", path)
    # The raw format needs both cameras and the fiducial touches; refuse a map that cannot
    # produce them here rather than after converting a long bag.
    ct = _Table(t.pop("camera", dict, required=True), "camera", path, CAMERAS)
    cameras = {name: _camera(ct.pop(name, dict, required=True), f"camera.{name}", path)
               for name in CAMERAS}
    ct.done()
    fiducials = _fiducials(t.pop("fiducials", dict, required=True), "fiducials", path)
    t.done()
    tm = TopicMap(proprio=proprio, command=command, cameras=cameras, fiducials=fiducials,
                  typestore=typestore, motion_scale=motion_scale, path=str(path))
    _check_topic_types(tm, path)
    return tm


def _check_topic_types(tm: TopicMap, path: Path) -> None:
    """One topic carries one message type; refuse a map that expects two."""
    seen: dict[str, str] = {}
    for topic, mtype in _all_topic_uses(tm):
        if topic in seen and mtype and seen[topic] and seen[topic] != mtype:
            raise InputError(f"topic {topic} is mapped as both {_short(seen[topic])} and "
                             f"{_short(mtype)}", path)
        seen.setdefault(topic, mtype)


def _all_topic_uses(tm: TopicMap):
    for s in (tm.proprio, tm.command):
        if s is None:
            continue
        yield s.topic, s.type
        for src in (s.theta, s.gripper):
            if src.topic is not None:
                yield src.topic, src.type or ""
    for cam in tm.cameras.values():
        yield cam.topic, cam.type
        if cam.info_topic:
            yield cam.info_topic, CAMERA_INFO
    if tm.fiducials is not None and tm.fiducials.topic:
        yield tm.fiducials.topic, tm.fiducials.type or ""


def load_topic_map(path: Path) -> TopicMap:
    """Read and validate a topic-map TOML file."""
    path = Path(path)
    if not path.is_file():
        raise InputError("topic map not found", path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputError("topic map is not UTF-8 text", path) from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"not valid TOML: {e}", path) from None
    return parse_topic_map(data, path)
