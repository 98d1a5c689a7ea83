"""Build real ROS1 / ROS2 bags for the rosbag tests, with rosbags' own writers.

Messages are made from the typestore's classes, so the bytes are what a ROS publisher
would have recorded. Header stamps and record times are set independently.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.typesys import Stores, get_typestore

from rcmact_cli.core import formats as F

ROS1 = "ros1"
MCAP = "mcap"
SQLITE = "sqlite3"


class Msgs:
    """Message factories for one typestore (ROS1 Noetic or ROS2 Humble)."""

    def __init__(self, kind: str):
        self.kind = kind
        self.ts = get_typestore(Stores.ROS1_NOETIC if kind == ROS1 else Stores.ROS2_HUMBLE)
        self.T = self.ts.types

    def header(self, t_ns: int, frame_id: str = "") -> Any:
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000),
                                                      nanosec=int(t_ns % 1_000_000_000))
        H = self.T["std_msgs/msg/Header"]
        if self.kind == ROS1:
            return H(seq=0, stamp=stamp, frame_id=frame_id)
        return H(stamp=stamp, frame_id=frame_id)

    def joint_state(self, t_ns: int, names: list[str], pos: list[float]) -> Any:
        return self.T["sensor_msgs/msg/JointState"](
            header=self.header(t_ns), name=list(names), position=np.asarray(pos, dtype=np.float64),
            velocity=np.zeros(0), effort=np.zeros(0))

    def pose_stamped(self, t_ns: int, xyz, quat_xyzw=(0.0, 0.0, 0.0, 1.0)) -> Any:
        P = self.T
        pose = P["geometry_msgs/msg/Pose"](
            position=P["geometry_msgs/msg/Point"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
            orientation=P["geometry_msgs/msg/Quaternion"](*(float(v) for v in quat_xyzw)))
        return P["geometry_msgs/msg/PoseStamped"](header=self.header(t_ns), pose=pose)

    def point_stamped(self, t_ns: int, xyz, frame_id: str = "") -> Any:
        pt = self.T["geometry_msgs/msg/Point"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))
        return self.T["geometry_msgs/msg/PointStamped"](header=self.header(t_ns, frame_id), point=pt)

    def image(self, t_ns: int, rgb: np.ndarray, encoding: str = "rgb8", pad: int = 0) -> Any:
        """An Image in `encoding` from an (H, W, 3) RGB array; `pad` extra bytes per row."""
        if encoding == "bgr8":
            arr = rgb[..., ::-1]
        elif encoding == "mono8":
            arr = rgb[..., :1]
        else:
            arr = rgb
        h, w, c = arr.shape
        rows = np.zeros((h, w * c + pad), dtype=np.uint8)
        rows[:, : w * c] = arr.reshape(h, w * c)
        return self.T["sensor_msgs/msg/Image"](
            header=self.header(t_ns), height=h, width=w, encoding=encoding, is_bigendian=0,
            step=w * c + pad, data=rows.reshape(-1))

    def compressed(self, t_ns: int, rgb: np.ndarray, fmt: str = "jpeg") -> Any:
        """A CompressedImage; cv2 encodes BGR, so the RGB array is flipped first."""
        ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", np.ascontiguousarray(rgb[..., ::-1]))
        assert ok
        return self.T["sensor_msgs/msg/CompressedImage"](
            header=self.header(t_ns), format=f"rgb8; {fmt} compressed bgr8",
            data=np.asarray(buf, dtype=np.uint8).reshape(-1))

    def camera_info(self, t_ns: int, K: np.ndarray, w: int, h: int) -> Any:
        C = self.T["sensor_msgs/msg/CameraInfo"]
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                         do_rectify=False)
        up = self.kind == ROS1  # ROS1 spells the matrices D, K, R, P
        kw = {("D" if up else "d"): np.zeros(5), ("K" if up else "k"): np.asarray(K, float).reshape(9),
              ("R" if up else "r"): np.eye(3).reshape(9), ("P" if up else "p"): np.zeros(12)}
        return C(header=self.header(t_ns), height=h, width=w, distortion_model="plumb_bob",
                 binning_x=0, binning_y=0, roi=roi, **kw)


def write_bag(path: Path, kind: str, msgs: Msgs, records: list[tuple[str, str, int, Any]]) -> Path:
    """Write (topic, msgtype, record_t_ns, message) rows; returns the bag path (file or folder)."""
    ts = msgs.ts
    if kind == ROS1:
        from rosbags.rosbag1 import Writer

        ctx = Writer(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        ctx = Writer(path, version=9,
                     storage_plugin=StoragePlugin.MCAP if kind == MCAP else StoragePlugin.SQLITE3)
        ser = ts.serialize_cdr
    with ctx as w:
        conns = {}
        for topic, mtype, _, _ in records:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, mtype, typestore=ts)
        for topic, mtype, t, msg in sorted(records, key=lambda r: r[2]):
            w.write(conns[topic], t, ser(msg, mtype))
    return path


def make_image(i: int, h: int = 24, w: int = 32) -> np.ndarray:
    """A smooth, frame-dependent (H, W, 3) RGB image (smooth so JPEG error stays small)."""
    yy, xx = np.mgrid[0:h, 0:w]
    r = (xx * 255 // max(w - 1, 1))
    g = (yy * 255 // max(h - 1, 1))
    b = np.full_like(xx, (40 + 20 * i) % 256)
    return np.stack([r, g, b], axis=-1).astype(np.uint8)




def check_raw(path: Path) -> None:
    """Assert `path` is a complete, valid rcmact-raw file (the contract ingest relies on)."""
    import h5py

    with h5py.File(path, "r") as f:
        a = f.attrs
        assert F.attr_str(a[F.A_FORMAT]) == F.RAW_FORMAT
        assert int(a[F.A_VERSION]) == F.FORMAT_VERSION
        assert F.attr_str(a[F.A_LENGTH_UNIT]) == "mm"
        assert F.attr_str(a[F.A_EPISODE_ID])
        assert F.attr_str(a[F.A_SOURCE]).startswith("rosbag:")
        for k in (F.A_STAGE, F.A_CONFIG, F.A_INPUTS, F.A_RCMACT_VERSION):
            assert k in a
        for grp in (F.PROPRIO, F.COMMAND):
            if grp not in f and grp == F.COMMAND:
                continue
            t, q = f[grp][F.T_NS], f[grp][F.Q]
            assert t.dtype == np.int64 and q.dtype == np.float64
            assert q.shape == (t.shape[0], F.Q_DIM) and t.shape[0] > 0
            assert np.all(np.diff(t[()]) > 0)
            assert np.isfinite(q[()]).all()
        for cam in f.get(F.CAMERA, {}):
            g = f[F.CAMERA][cam]
            t, fr = g[F.T_NS], g[F.FRAMES]
            assert t.dtype == np.int64 and np.all(np.diff(t[()]) > 0)
            assert fr.shape[0] == t.shape[0]
            if fr.ndim == 4:
                assert fr.dtype == np.uint8 and fr.shape[3] == 3 and fr.chunks == (1,) + fr.shape[1:]
            else:
                assert F.attr_str(fr.attrs[F.A_ENCODING]) in F.ENCODINGS
            if F.A_K in g.attrs:
                assert np.asarray(g.attrs[F.A_K]).shape == (3, 3)
        if F.FIDUCIALS in f:
            k = f[F.FID_IDS].shape[0]
            assert f[F.FID_P].shape == (k, 3) and f[F.FID_T].shape == (k,)
