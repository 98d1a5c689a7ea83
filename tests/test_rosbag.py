"""ROS bag -> rcmact-raw: real ROS1 / ROS2 (MCAP, sqlite3) bags written with rosbags, converted, read back."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from rcmact_cli.core import formats as F
from rcmact_cli.core.errors import InputError
from rcmact_cli.io.rosbag import bag_to_raw, is_bag, load_topic_map, twist_angle
from rosbag_helpers import MCAP, ROS1, SQLITE, Msgs, check_raw, make_image, write_bag

BASE = 1_700_000_000_123_456_789  # header clock (ns)
REC = 5_000_000  # record time runs 5 ms (+ jitter) behind the header stamps
DT = 16_666_667  # 60 Hz
K_LEFT = np.array([[400.0, 0, 16], [0, 410.0, 12], [0, 0, 1]])

ROS1_MAP = """
[proprio]
topic = "/psm/js"
type = "sensor_msgs/JointState"
joints = ["x", "y", "z", "roll", "jaw"]
scale = 1000.0

[command]
topic = "/psm/cmd"
type = "sensor_msgs/JointState"
joints = [0, 1, 2, 3, 4]
scale = 1000.0

[camera.left]
topic = "/cam/left/image_raw"
type = "sensor_msgs/Image"
info_topic = "/cam/left/camera_info"

[camera.right]
topic = "/cam/right/image/compressed"
type = "sensor_msgs/CompressedImage"
K = [[500.0, 0.0, 16.0], [0.0, 500.0, 12.0], [0.0, 0.0, 1.0]]

[fiducials]
topic = "/fiducials"
type = "geometry_msgs/PointStamped"
ids = "frame_id"
scale = 1000.0
"""


def _q_true(i: int) -> list[float]:
    """x, y, z (m), roll (rad), jaw (0..1) of sample i."""
    return [0.01 + 1e-4 * i, -0.02 + 2e-4 * i, 0.03 - 1e-4 * i, 0.1 * i - 1.0, (i % 10) / 10]


def _stamps(rng: np.random.Generator, n: int, period: int, start: int = BASE) -> list[int]:
    return [start + i * period + int(rng.integers(-period // 10, period // 10)) for i in range(n)]


def ros1_records(m: Msgs, rng: np.random.Generator, *, proprio_stamps: list[int] | None = None):
    """A ROS1 episode: proprio, command, two cameras, camera info, three fiducial touches."""
    recs = []
    names = ["x", "y", "z", "roll", "jaw", "extra"]
    ps = proprio_stamps or _stamps(rng, 30, DT)
    for i, t in enumerate(ps):
        q = _q_true(i) + [9.0]
        order = list(range(6)) if i % 2 == 0 else list(range(5, -1, -1))  # names reorder
        recs.append(("/psm/js", "sensor_msgs/msg/JointState", t + REC + int(rng.integers(0, 3e6)),
                     m.joint_state(t, [names[j] for j in order], [q[j] for j in order])))
    for i, t in enumerate(_stamps(rng, 30, DT, BASE + 4_000_000)):
        recs.append(("/psm/cmd", "sensor_msgs/msg/JointState", t + REC,
                     m.joint_state(t, names[:5], [v + 1e-3 for v in _q_true(i)])))
    for i, t in enumerate(_stamps(rng, 8, 2 * DT)):
        recs.append(("/cam/left/image_raw", "sensor_msgs/msg/Image", t + REC + 2_000_000,
                     m.image(t, make_image(i), "bgr8", pad=4)))
        recs.append(("/cam/right/image/compressed", "sensor_msgs/msg/CompressedImage",
                     t + REC + 1_000_000, m.compressed(t + 3_000_000, make_image(i + 1), "jpeg")))
    for j, t in enumerate((BASE, BASE + 100 * DT)):
        recs.append(("/cam/left/camera_info", "sensor_msgs/msg/CameraInfo", t + REC,
                     m.camera_info(t, K_LEFT, 32, 24)))
    for j, (fid, p) in enumerate([(7, (0.01, 0, 0)), (3, (0, 0.012, 0)), (5, (0, 0, 0.011))]):
        t = BASE - (3 - j) * 1_000_000_000
        recs.append(("/fiducials", "geometry_msgs/msg/PointStamped", t + REC,
                     m.point_stamped(t, p, f"fiducial_{fid}")))
    return recs, ps


@pytest.fixture
def ros1_bag(tmp_path: Path):
    m = Msgs(ROS1)
    recs, ps = ros1_records(m, np.random.default_rng(1))
    bag = write_bag(tmp_path / "run1.bag", ROS1, m, recs)
    mp = tmp_path / "map.toml"
    mp.write_text(ROS1_MAP)
    return bag, mp, recs, ps


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _topic(recs, topic):
    return [r for r in recs if r[0] == topic]


def test_ros1_round_trip(ros1_bag, tmp_path: Path):
    bag, mp, recs, ps = ros1_bag
    out = tmp_path / "out" / "run1.h5"
    seen = []
    bag_to_raw(bag, load_topic_map(mp), out, progress=lambda *a: seen.append(a))
    check_raw(out)
    assert seen[-1][1] == seen[-1][2] == len(recs)
    with h5py.File(out, "r") as f:
        assert F.attr_str(f.attrs[F.A_EPISODE_ID]) == "run1"
        assert F.attr_str(f.attrs[F.A_SOURCE]) == "rosbag:run1.bag"
        assert F.attr_str(f.attrs[F.A_STAGE]) == "rosbag"
        assert F.attr_str(f.attrs[F.A_FORMAT]) == F.RAW_FORMAT
        # Header stamps, not record times.
        np.testing.assert_array_equal(f["proprio/t_ns"][()], ps)
        q = f["proprio/q"][()]
        want = np.array([_q_true(i) for i in range(len(ps))])
        want[:, :3] *= 1000.0
        np.testing.assert_allclose(q, want, rtol=0, atol=1e-12)  # despite reordered joint names
        cmd = [r[3] for r in _topic(recs, "/psm/cmd")]
        np.testing.assert_array_equal(f["command/t_ns"][()], [_stamp(c) for c in cmd])
        np.testing.assert_allclose(f["command/q"][:, :3], [np.asarray(c.position[:3]) * 1000 for c in cmd])
        # bgr8 with padded rows -> exact RGB frames.
        left = _topic(recs, "/cam/left/image_raw")
        fr = f["camera/left/frames"]
        assert fr.shape == (8, 24, 32, 3) and fr.dtype == np.uint8 and fr.chunks == (1, 24, 32, 3)
        for i in range(8):
            np.testing.assert_array_equal(fr[i], make_image(i))
        np.testing.assert_array_equal(f["camera/left/t_ns"][()], [_stamp(r[3]) for r in left])
        np.testing.assert_allclose(f["camera/left"].attrs["K"], K_LEFT)
        # CompressedImage -> the JPEG bytes as stored, vlen, with the encoding attr.
        right = _topic(recs, "/cam/right/image/compressed")
        rf = f["camera/right/frames"]
        assert F.attr_str(rf.attrs[F.A_ENCODING]) == "jpeg" and rf.shape == (8,)
        for i in range(8):
            assert bytes(rf[i]) == bytes(right[i][3].data)
            rgb = cv2.imdecode(rf[i], cv2.IMREAD_COLOR)[..., ::-1]
            assert np.abs(rgb.astype(int) - make_image(i + 1)).mean() < 4  # colour order kept
        np.testing.assert_array_equal(f["camera/right/t_ns"][()], [_stamp(r[3]) for r in right])
        assert f["camera/right"].attrs["K"][0, 0] == 500.0
        # Fiducials: ids from frame_id, m -> mm, their own stamps.
        np.testing.assert_array_equal(f[F.FID_IDS][()], [7, 3, 5])
        np.testing.assert_allclose(f[F.FID_P][()], [[10, 0, 0], [0, 12, 0], [0, 0, 11]])
        np.testing.assert_array_equal(f[F.FID_T][()], [BASE - 3_000_000_000, BASE - 2_000_000_000,
                                                       BASE - 1_000_000_000])


def test_ros1_output_passes_raw_validation_and_ingest(ros1_bag, tmp_path: Path):
    from rcmact_cli.core.raw import validate_raw
    from rcmact_cli.stages import ingest

    bag, mp, _, ps = ros1_bag
    out = tmp_path / "x.h5"
    bag_to_raw(bag, load_topic_map(mp), out, episode_id="ep-7")
    with F.open_h5(out) as f:
        info = validate_raw(f, out)
    assert info.episode_id == "ep-7" and info.n_fiducials == 3
    res = ingest.run(ingest.IngestConfig(inputs=(bag,), out=tmp_path / "ing", topic_map=mp))
    assert len(res.episodes) == 1 and not res.rejected
    with h5py.File(tmp_path / "ing" / "run1.h5", "r") as f:
        np.testing.assert_array_equal(f["proprio/t_ns"][()], ps)


def test_same_bag_same_output(ros1_bag, tmp_path: Path):
    bag, mp, _, _ = ros1_bag
    tm = load_topic_map(mp)
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    bag_to_raw(bag, tm, a)
    bag_to_raw(bag, tm, b)
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        assert dict(fa.attrs) == dict(fb.attrs)
        keys = []
        fa.visititems(lambda k, o: keys.append(k) if isinstance(o, h5py.Dataset) else None)
        assert len(keys) >= 10
        for k in keys:
            x, y = fa[k][()], fb[k][()]
            if x.dtype == object:
                assert all(bytes(u) == bytes(v) for u, v in zip(x, y))
            else:
                np.testing.assert_array_equal(x, y)


# --- ROS2 -------------------------------------------------------------------------------
MCAP_MAP = """
motion_scale = 0.25

[proprio]
topic = "/arm/pose"
type = "geometry_msgs/PoseStamped"
scale = 1000.0
theta = { axis = [0.0, 0.0, 2.0] }
gripper = { topic = "/arm/jaw", joint = "jaw", scale = 0.5 }

[camera.left]
topic = "/left/image"
type = "sensor_msgs/Image"

[camera.right]
topic = "/right/image/compressed"
type = "sensor_msgs/CompressedImage"
info_topic = "/right/info"

[fiducials]
ids = [1, 2, 3]
p = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
scale = 10.0
reference = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]
"""


def test_mcap_pose_theta_from_orientation_gripper_zero_order_hold(tmp_path: Path):
    m = Msgs(MCAP)
    rng = np.random.default_rng(2)
    recs = []
    ps = _stamps(rng, 40, DT)
    angles = np.linspace(2.8, 3.6, 40)  # crosses +pi: the twist angle wraps, theta must not
    for i, t in enumerate(ps):
        a = angles[i]
        recs.append(("/arm/pose", "geometry_msgs/msg/PoseStamped", t + REC,
                     m.pose_stamped(t, (0.001 * i, 0.002, -0.003 * i),
                                    (0.0, 0.0, math.sin(a / 2), math.cos(a / 2)))))
    # Jaw at 20 Hz, first stamp after the third pose: the first poses have no gripper yet.
    js = [ps[2] + 1 + i * 50_000_000 for i in range(13)]
    for i, t in enumerate(js):
        recs.append(("/arm/jaw", "sensor_msgs/msg/JointState", t + 2 * REC,
                     m.joint_state(t, ["wrist", "jaw"], [5.0, 0.1 * (i % 20)])))
    for i, t in enumerate(_stamps(rng, 6, 3 * DT)):
        recs.append(("/left/image", "sensor_msgs/msg/Image", t + REC, m.image(t, make_image(i), "rgb8")))
        recs.append(("/right/image/compressed", "sensor_msgs/msg/CompressedImage", t + REC,
                     m.compressed(t + 1000, make_image(i + 3), "png")))
    recs.append(("/right/info", "sensor_msgs/msg/CameraInfo", BASE, m.camera_info(BASE, K_LEFT, 32, 24)))
    bag = write_bag(tmp_path / "ep_mcap", MCAP, m, recs)
    mcap_file = next(bag.glob("*.mcap"))
    mp = tmp_path / "map.toml"
    mp.write_text(MCAP_MAP)
    tm = load_topic_map(mp)

    for src in (bag, mcap_file):  # the bag folder and the bare .mcap file
        assert is_bag(src)
        out = tmp_path / f"{src.name}.h5"
        bag_to_raw(src, tm, out)
        check_raw(out)
        with h5py.File(out, "r") as f:
            t = f["proprio/t_ns"][()]
            q = f["proprio/q"][()]
            assert float(f.attrs[F.A_MOTION_SCALE]) == 0.25
            # Poses before the first jaw stamp are dropped, not filled with an invented value.
            np.testing.assert_array_equal(t, ps[3:])
            np.testing.assert_allclose(q[:, 0], [1.0 * i for i in range(3, 40)], atol=1e-9)
            np.testing.assert_allclose(q[:, 3], angles[3:], atol=1e-9)  # unwrapped past pi
            assert q[:, 3].max() > math.pi
            # Zero-order hold: the latest jaw with stamp <= t, times scale 0.5.
            for ti, g in zip(t, q[:, 4]):
                j = max(k for k, s in enumerate(js) if s <= ti)
                assert g == pytest.approx(0.5 * 0.1 * (j % 20))
            np.testing.assert_array_equal(f["camera/left/frames"][()], np.stack([make_image(i) for i in range(6)]))
            rf = f["camera/right/frames"]
            assert F.attr_str(rf.attrs[F.A_ENCODING]) == "png"
            for i in range(6):  # PNG is lossless: exact RGB after decode
                np.testing.assert_array_equal(cv2.imdecode(rf[i], cv2.IMREAD_COLOR)[..., ::-1],
                                              make_image(i + 3))
            np.testing.assert_allclose(f["camera/right"].attrs["K"], K_LEFT)
            assert "K" not in f["camera/left"].attrs
            np.testing.assert_array_equal(f[F.FID_IDS][()], [1, 2, 3])
            np.testing.assert_allclose(f[F.FID_P][()], 10 * np.eye(3))
            np.testing.assert_array_equal(f[F.FID_T][()], [t[0]] * 3)  # listed: at episode start
            assert f[F.PHANTOM_REF].shape == (3, 3)
        assert F.attr_str(h5py.File(out, "r").attrs[F.A_EPISODE_ID]) == src.stem


SQLITE_MAP = """
typestore = "ros2_humble"

[proprio]
topic = "/tip"
type = "geometry_msgs/msg/PoseStamped"
theta = { value = 0.25 }
gripper = { topic = "/grip", type = "sensor_msgs/JointState", field = "position[0]" }

[camera.left]
topic = "/l"
type = "sensor_msgs/Image"

[camera.right]
topic = "/r"
type = "sensor_msgs/Image"

[fiducials]
topic = "/touch"
type = "geometry_msgs/PoseStamped"
ids = [4, 5, 6]
"""


def test_sqlite3_bag_folder(tmp_path: Path):
    m = Msgs(SQLITE)
    recs = []
    ps = [BASE + i * DT for i in range(10)]
    for i, t in enumerate(ps):
        recs.append(("/tip", "geometry_msgs/msg/PoseStamped", t, m.pose_stamped(t, (i, 2 * i, 3.0))))
        recs.append(("/grip", "sensor_msgs/msg/JointState", t - 10,
                     m.joint_state(t - 10, ["g"], [i / 10])))
    for i in range(3):
        t = BASE + i * 3 * DT
        recs.append(("/l", "sensor_msgs/msg/Image", t, m.image(t, make_image(i), "mono8")))
        recs.append(("/r", "sensor_msgs/msg/Image", t, m.image(t, make_image(i), "rgb8")))
        recs.append(("/touch", "geometry_msgs/msg/PoseStamped", t - 10**9,
                     m.pose_stamped(t - 10**9, (i, 0, 0))))
    bag = write_bag(tmp_path / "sq", SQLITE, m, recs)
    assert (bag / "metadata.yaml").is_file() and is_bag(bag)
    out = tmp_path / "sq.h5"
    bag_to_raw(bag, _map(tmp_path, SQLITE_MAP), out)
    check_raw(out)
    with h5py.File(out, "r") as f:
        q = f["proprio/q"][()]
        np.testing.assert_allclose(q, [[i, 2 * i, 3, 0.25, i / 10] for i in range(10)])
        left = f["camera/left/frames"][()]
        np.testing.assert_array_equal(left[1], np.repeat(make_image(1)[..., :1], 3, axis=2))
        np.testing.assert_array_equal(f[F.FID_IDS][()], [4, 5, 6])
        np.testing.assert_allclose(f[F.FID_P][:, 0], [0, 1, 2])


def _map(tmp_path: Path, text: str):
    p = tmp_path / "m.toml"
    p.write_text(text)
    return load_topic_map(p)


def test_is_bag(tmp_path: Path):
    (tmp_path / "a.bag").write_bytes(b"x")
    (tmp_path / "b.h5").write_bytes(b"x")
    (tmp_path / "d").mkdir()
    assert is_bag(tmp_path / "a.bag") and not is_bag(tmp_path / "b.h5")
    assert not is_bag(tmp_path / "d") and not is_bag(tmp_path / "missing.mcap")
    (tmp_path / "d" / "metadata.yaml").write_text("x")
    assert is_bag(tmp_path / "d")


def test_twist_angle():
    for a in (-3.0, -0.5, 0.0, 1.0, 3.1):
        q = (0.0, math.sin(a / 2), 0.0, math.cos(a / 2))
        assert twist_angle(q, (0.0, 1.0, 0.0)) == pytest.approx(a)
        assert twist_angle(tuple(-v for v in q), (0.0, 1.0, 0.0)) == pytest.approx(a)  # -q, same rotation
        assert twist_angle(q, (1.0, 0.0, 0.0)) == pytest.approx(0.0)


# --- bad bags ---------------------------------------------------------------------------
def _convert_err(bag: Path, mp_text: str, tmp_path: Path) -> str:
    out = tmp_path / "bad.h5"
    with pytest.raises(InputError) as e:
        bag_to_raw(bag, _map(tmp_path, mp_text), out)
    assert not out.exists()  # atomic: nothing half-written
    assert str(bag) in str(e.value)
    return str(e.value)


def test_missing_topic(ros1_bag, tmp_path: Path):
    bag = ros1_bag[0]
    msg = _convert_err(bag, ROS1_MAP.replace('"/psm/cmd"', '"/psm/setpoint_js"'), tmp_path)
    assert "/psm/setpoint_js" in msg and "not in the bag" in msg and "/psm/js" in msg


def test_wrong_message_type(ros1_bag, tmp_path: Path):
    bag = ros1_bag[0]
    text = ROS1_MAP.replace('topic = "/cam/left/image_raw"\ntype = "sensor_msgs/Image"',
                            'topic = "/cam/left/image_raw"\ntype = "sensor_msgs/CompressedImage"')
    msg = _convert_err(bag, text, tmp_path)
    assert "/cam/left/image_raw" in msg and "sensor_msgs/Image" in msg and "CompressedImage" in msg


def test_missing_field_and_joint(ros1_bag, tmp_path: Path):
    bag = ros1_bag[0]
    base = ROS1_MAP.replace('joints = ["x", "y", "z", "roll", "jaw"]', 'joints = ["x", "y", "z", "roll"]')
    msg = _convert_err(bag, base.replace('scale = 1000.0\n\n[command]',
                                         'scale = 1000.0\ngripper = { topic = "/psm/cmd", type = '
                                         '"sensor_msgs/JointState", field = "position[9]" }\n\n[command]'),
                       tmp_path)
    assert "/psm/cmd" in msg and "position[9]" in msg
    msg = _convert_err(bag, base.replace('scale = 1000.0\n\n[command]',
                                         'scale = 1000.0\ngripper = { topic = "/psm/cmd", type = '
                                         '"sensor_msgs/JointState", field = "effrt[0]" }\n\n[command]'),
                       tmp_path)
    assert "effrt" in msg and "effort" in msg  # names the fields that do exist
    msg = _convert_err(bag, ROS1_MAP.replace('"roll", "jaw"]', '"roll", "jaw_joint"]'), tmp_path)
    assert "/psm/js" in msg and "jaw_joint" in msg


def _bad_stamp_bag(tmp_path: Path, stamps: list[int]) -> Path:
    m = Msgs(ROS1)
    recs, _ = ros1_records(m, np.random.default_rng(3), proprio_stamps=stamps)
    return write_bag(tmp_path / "bad.bag", ROS1, m, recs)


@pytest.mark.parametrize("kind", ["repeat", "backwards", "zero"])
def test_bad_stamps(tmp_path: Path, kind: str):
    ps = [BASE + i * DT for i in range(30)]
    if kind == "repeat":
        ps[10] = ps[9]
    elif kind == "backwards":
        ps[10] = ps[9] - 1000
    else:
        ps = [0] * 30
    bag = _bad_stamp_bag(tmp_path, ps)
    msg = _convert_err(bag, ROS1_MAP, tmp_path)
    assert "/psm/js" in msg
    assert {"repeat": "repeats", "backwards": "goes backwards", "zero": "missing"}[kind] in msg


def test_unreadable_bag(tmp_path: Path):
    bag = tmp_path / "junk.bag"
    bag.write_bytes(b"not a bag at all")
    assert "cannot read bag" in _convert_err(bag, ROS1_MAP, tmp_path)


def test_cli_ingest_bag(ros1_bag, tmp_path: Path):
    """`rcmact ingest run.bag --topic-map map.toml --out dir --json`; a bad map exits 2, one line."""
    import json

    from typer.testing import CliRunner

    from rcmact_cli.cli import app

    bag, mp, _, ps = ros1_bag
    r = CliRunner().invoke(app, ["ingest", str(bag), "--topic-map", str(mp), "--out",
                                 str(tmp_path / "ing"), "--json"])
    assert r.exit_code == 0, r.output
    rows = json.loads(r.output)["episodes"]
    assert [e["episode_id"] for e in rows] == ["run1"] and rows[0]["streams"]["proprio"]["count"] == len(ps)
    bad = tmp_path / "bad.toml"
    bad.write_text(ROS1_MAP.replace("[proprio]", "[propio]"))
    r = CliRunner().invoke(app, ["ingest", str(bag), "--topic-map", str(bad), "--out",
                                 str(tmp_path / "ing2"), "--strict"])
    assert r.exit_code == 2
    assert "propio" in r.output and "unknown key" in r.output and len(r.output.strip().splitlines()) == 1


@pytest.mark.parametrize("case,words", [
    ("mono16", "encoding 'mono16' is not supported"),
    ("resize", "earlier frames 32x24"),
    ("mixed", "is png, earlier frames jpeg"),
    ("notimage", "neither JPEG nor PNG"),
])
def test_bad_images(tmp_path: Path, case: str, words: str):
    m = Msgs(ROS1)
    recs, _ = ros1_records(m, np.random.default_rng(4))
    out = []
    n_left = n_right = 0
    for topic, mtype, t, msg in recs:
        if topic == "/cam/left/image_raw":
            n_left += 1
            if case == "mono16" and n_left == 3:
                msg.encoding = "mono16"
            if case == "resize" and n_left == 3:
                msg = m.image(_stamp(msg), make_image(0, h=12, w=16), "rgb8")
        if topic == "/cam/right/image/compressed":
            n_right += 1
            if case == "mixed" and n_right == 2:
                msg = m.compressed(_stamp(msg), make_image(0), "png")
            if case == "notimage" and n_right == 2:
                msg.data = np.arange(100, dtype=np.uint8)
        out.append((topic, mtype, t, msg))
    bag = write_bag(tmp_path / "img.bag", ROS1, m, out)
    msg = _convert_err(bag, ROS1_MAP, tmp_path)
    assert words in msg, msg
    assert ("/cam/left/image_raw" if case in ("mono16", "resize") else "/cam/right/image/compressed") in msg


def test_theta_from_other_pose_topic_unwrapped_and_held(tmp_path: Path):
    m = Msgs(MCAP)
    ps = [BASE + i * DT for i in range(20)]
    angles = np.linspace(-2.9, -3.5, 10)  # crosses -pi
    os_ = [BASE - 1 + 2 * i * DT for i in range(10)]  # 30 Hz, first one before the first sample
    recs = [("/js", "sensor_msgs/msg/JointState", t, m.joint_state(t, ["a", "b", "c"], [i, 0, 0]))
            for i, t in enumerate(ps)]
    recs += [("/orient", "geometry_msgs/msg/PoseStamped", t,
              m.pose_stamped(t, (0, 0, 0), (math.sin(a / 2), 0.0, 0.0, math.cos(a / 2))))
             for t, a in zip(os_, angles)]
    for i in range(3):
        t = BASE + i * DT
        recs.append(("/l", "sensor_msgs/msg/Image", t, m.image(t, make_image(i), "rgb8")))
        recs.append(("/r", "sensor_msgs/msg/Image", t, m.image(t, make_image(i), "rgb8")))
    bag = write_bag(tmp_path / "th", MCAP, m, recs)
    text = SQLITE_MAP.replace('[proprio]\ntopic = "/tip"\ntype = "geometry_msgs/msg/PoseStamped"\n'
                              'theta = { value = 0.25 }\ngripper = { topic = "/grip", type = '
                              '"sensor_msgs/JointState", field = "position[0]" }',
                              '[proprio]\ntopic = "/js"\ntype = "sensor_msgs/JointState"\n'
                              'joints = [0, 1, 2]\ntheta = { topic = "/orient", axis = [1.0, 0.0, 0.0] }\n'
                              'gripper = { value = 1.0 }')
    text = text.split("[fiducials]")[0] + "[fiducials]\np = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]\n"
    out = tmp_path / "th.h5"
    bag_to_raw(bag, _map(tmp_path, text), out)
    check_raw(out)
    with h5py.File(out, "r") as f:
        q = f["proprio/q"][()]
        assert len(q) == 20  # the first pose precedes every sample: nothing dropped
        np.testing.assert_allclose(q[:, 3], np.repeat(angles, 2), atol=1e-9)  # held 2 samples each
        assert q[:, 3].min() < -math.pi
        np.testing.assert_allclose(q[:, 4], 1.0)
