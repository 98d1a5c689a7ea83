"""Topic-map TOML: strict parsing, errors that name the key, and the shipped example end to end."""

from __future__ import annotations

import re
from pathlib import Path

import h5py
import numpy as np
import pytest

from rcmact_cli.core.errors import InputError
from rcmact_cli.io.rosbag import bag_to_raw, load_topic_map
from rcmact_cli.io.topicmap import JOINT_STATE, POSE_STAMPED
from rosbag_helpers import ROS1, Msgs, check_raw, make_image, write_bag

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "sample_data" / "topic_map.example.toml"

MINIMAL = """
[proprio]
topic = "/js"
type = "sensor_msgs/JointState"
joints = ["x", "y", "z", "roll", "jaw"]

[camera.left]
topic = "/l"
type = "sensor_msgs/Image"

[camera.right]
topic = "/r"
type = "sensor_msgs/CompressedImage"

[fiducials]
ids = [1, 2, 3]
p = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
"""


def _load(tmp_path: Path, text: str):
    p = tmp_path / "map.toml"
    p.write_text(text)
    return load_topic_map(p)


def _err(tmp_path: Path, text: str) -> InputError:
    with pytest.raises(InputError) as e:
        _load(tmp_path, text)
    assert e.value.path == str(tmp_path / "map.toml")
    return e.value


def test_minimal_map(tmp_path: Path):
    tm = _load(tmp_path, MINIMAL)
    assert tm.proprio.type == JOINT_STATE and tm.proprio.joints == ("x", "y", "z")
    assert tm.proprio.theta.joint == "roll" and tm.proprio.gripper.joint == "jaw"
    assert tm.proprio.theta.topic is None  # same topic, same message
    assert tm.command is None and set(tm.cameras) == {"left", "right"}
    assert tm.topics() == {"/js": JOINT_STATE, "/l": "sensor_msgs/msg/Image",
                           "/r": "sensor_msgs/msg/CompressedImage"}
    # ROS2 spelling is accepted too, and means the same.
    assert _load(tmp_path, MINIMAL.replace("sensor_msgs/JointState", "sensor_msgs/msg/JointState")) == \
        _load(tmp_path, MINIMAL)


def test_bad_toml(tmp_path: Path):
    e = _err(tmp_path, MINIMAL + "\n[proprio\n")
    assert "not valid TOML" in str(e)


@pytest.mark.parametrize("old,new,field,words", [
    ('topic = "/js"', 'topik = "/js"', "proprio.topik", "unknown key"),
    ('[proprio]', 'frobnicate = 1\n[proprio]', "frobnicate", "unknown key"),
    ('type = "sensor_msgs/Image"', 'type = "sensor_msgs/Image"\nencoding = "rgb8"',
     "camera.left.encoding", "unknown key"),
    ('joints = ["x", "y", "z", "roll", "jaw"]',
     'joints = ["x", "y", "z", "roll"]\ngripper = { joint = "jaw", sclae = 2.0 }',
     "proprio.gripper.sclae", "unknown key"),
    ('[camera.right]', '[camera.middle]\ntopic = "/m"\ntype = "sensor_msgs/Image"\n[camera.right]',
     "camera.middle", "unknown key"),
    ('topic = "/js"', 'topic = "/js"\nscale = "1000"', "proprio.scale", "expected a number"),
    ('topic = "/js"', 'topic = "/js"\nscale = true', "proprio.scale", "boolean"),
    ('topic = "/js"', 'topic = "/js"\nscale = -1.0', "proprio.scale", "positive"),
    ('topic = "/js"', 'topic = 5', "proprio.topic", "expected a string"),
    ('joints = ["x", "y", "z", "roll", "jaw"]', 'joints = "x"', "proprio.joints", "expected an array"),
    ('joints = ["x", "y", "z", "roll", "jaw"]', 'joints = ["x", "y"]', "proprio.joints", "3 to 5"),
    ('joints = ["x", "y", "z", "roll", "jaw"]', 'joints = ["x", "y", 1.5]', "proprio.joints[2]",
     "name or a 0-based index"),
    ('topic = "/js"\ntype = "sensor_msgs/JointState"', 'topic = "/js"\ntype = "sensor_msgs/Imu"',
     "proprio.type", "not supported"),
    ('topic = "/js"\n', '', "proprio.topic", "required"),
    ('joints = ["x", "y", "z", "roll", "jaw"]', 'joints = ["x", "y", "z", "roll"]',
     "proprio.gripper", "required"),
    ('joints = ["x", "y", "z", "roll", "jaw"]',
     'joints = ["x", "y", "z", "roll", "jaw"]\ngripper = { value = 0.0 }', "proprio.gripper",
     "given twice"),
    ('type = "sensor_msgs/CompressedImage"', 'type = "sensor_msgs/CompressedImage"\nK = [[1.0, 0.0]]',
     "camera.right.K", "3x3"),
    ('type = "sensor_msgs/CompressedImage"', 'type = "sensor_msgs/CompressedImage"\nP = [[1.0, 0.0, 0.0]]',
     "camera.right.P", "3x4"),
    ('type = "sensor_msgs/CompressedImage"',
     'type = "sensor_msgs/CompressedImage"\nP = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]',
     "camera.right.P[0]", "4 numbers"),
    ('[camera.right]\ntopic = "/r"\ntype = "sensor_msgs/CompressedImage"\n', '', "camera.right",
     "required"),
    ('ids = [1, 2, 3]', 'ids = [1, 2]', "fiducials.ids", "2 ids for 3 points"),
    ('ids = [1, 2, 3]', 'ids = [1, 1, 3]', "fiducials.ids", "repeat"),
    ('ids = [1, 2, 3]', 'ids = [1, 2, 3]\ntopic = "/f"\ntype = "geometry_msgs/PointStamped"',
     "fiducials", "either `topic`"),
    ('[proprio]', 'typestore = "ros3"\n[proprio]', "typestore", "unknown typestore"),
])
def test_bad_keys_are_named(tmp_path: Path, old: str, new: str, field: str, words: str):
    assert old in MINIMAL
    e = _err(tmp_path, MINIMAL.replace(old, new, 1))
    assert e.field == field, str(e)
    assert words in str(e)


POSE = MINIMAL.replace('type = "sensor_msgs/JointState"\njoints = ["x", "y", "z", "roll", "jaw"]',
                       'type = "geometry_msgs/PoseStamped"\nTHETA\nGRIPPER')


@pytest.mark.parametrize("theta,gripper,field,words", [
    ('theta = "roll"', 'gripper = { value = 0.0 }', "proprio.theta.joint", "no joints"),
    ('theta = { axis = [0.0, 0.0, 0.0] }', 'gripper = { value = 0.0 }', "proprio.theta.axis", "zero"),
    ('theta = { axis = [0.0, 1.0] }', 'gripper = { value = 0.0 }', "proprio.theta.axis", "3 numbers"),
    ('theta = { joint = "roll", value = 1.0 }', 'gripper = { value = 0.0 }', "proprio.theta",
     "exactly one"),
    ('theta = { value = 1.0, topic = "/x" }', 'gripper = { value = 0.0 }', "proprio.theta.topic",
     "constant"),
    ('theta = { value = 0.0 }', 'gripper = { axis = [1.0, 0.0, 0.0] }', "proprio.gripper",
     "orientation"),
    ('theta = { value = 0.0 }', 'gripper = { topic = "/g", field = "position[0]" }',
     "proprio.gripper.type", "required"),
    ('theta = { value = 0.0 }', 'gripper = { topic = "/g", type = "sensor_msgs/JointState", '
     'field = "position[x]" }', "proprio.gripper.field", "not a field path"),
    ('theta = { value = 0.0 }', 'gripper = { joint = "jaw", type = "sensor_msgs/JointState" }',
     "proprio.gripper.type", "belongs with `topic`"),
    ('theta = { value = 0.0 }', 'gripper = { topic = "/l", joint = "jaw" }', None,
     "mapped as both"),
])
def test_bad_channel_sources(tmp_path: Path, theta: str, gripper: str, field, words: str):
    e = _err(tmp_path, POSE.replace("THETA", theta).replace("GRIPPER", gripper))
    assert e.field == field, str(e)
    assert words in str(e)


def test_pose_sources(tmp_path: Path):
    tm = _load(tmp_path, POSE.replace("THETA", 'theta = { axis = [0.0, 0.0, 2.0], scale = -1.0 }')
               .replace("GRIPPER", 'gripper = { topic = "/g", joint = 2, offset = 0.5 }'))
    assert tm.proprio.type == POSE_STAMPED
    assert tm.proprio.theta.axis == (0.0, 0.0, 1.0) and tm.proprio.theta.scale == -1.0  # normalised
    assert tm.proprio.gripper.type == JOINT_STATE and tm.proprio.gripper.joint == 2
    assert tm.topics()["/g"] == JOINT_STATE


def test_missing_map_file(tmp_path: Path):
    with pytest.raises(InputError, match="topic map not found"):
        load_topic_map(tmp_path / "nope.toml")


# --- the shipped example ----------------------------------------------------------------
def test_docs_show_the_example_file():
    doc = (REPO / "docs" / "rosbags.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", doc, flags=re.S)
    assert EXAMPLE.read_text() in blocks


def test_example_map_converts_a_bag(tmp_path: Path):
    """A bag laid out as the example map expects becomes a valid raw episode."""
    tm = load_topic_map(EXAMPLE)
    m = Msgs(ROS1)
    base, dt = 1_650_000_000_000_000_000, 16_666_667
    recs = []
    for i in range(20):
        t = base + i * dt
        recs.append(("/robot/tip_pose", "geometry_msgs/msg/PoseStamped", t + 7_000_000,
                     m.pose_stamped(t, (0.001 * i, 0.0, 0.0))))
        recs.append(("/robot/joint_states", "sensor_msgs/msg/JointState", t,
                     m.joint_state(t - 1000, ["roll", "jaw"], [0.01 * i, 0.4])))
        recs.append(("/robot/setpoint_js", "sensor_msgs/msg/JointState", t,
                     m.joint_state(t + 10, ["x", "y", "z", "roll", "jaw"], [0.001 * i, 0, 0, 0, 0.8])))
    for i in range(5):
        t = base + i * 4 * dt
        recs.append(("/stereo/left/image_raw/compressed", "sensor_msgs/msg/CompressedImage", t,
                     m.compressed(t, make_image(i), "jpeg")))
        recs.append(("/stereo/right/image_raw", "sensor_msgs/msg/Image", t, m.image(t, make_image(i), "bgr8")))
    recs.append(("/stereo/left/camera_info", "sensor_msgs/msg/CameraInfo", base,
                 m.camera_info(base, np.diag([300.0, 300.0, 1.0]), 32, 24)))
    for j in range(3):
        recs.append(("/calibration/fiducial_touch", "geometry_msgs/msg/PointStamped", base - 10**9 + j,
                     m.point_stamped(base - 10**9 + j, (0.01 * j, 0, 0), f"fid_{j + 1}")))
    bag = write_bag(tmp_path / "example.bag", ROS1, m, recs)
    out = tmp_path / "example.h5"
    bag_to_raw(bag, tm, out)
    check_raw(out)
    with h5py.File(out, "r") as f:
        q = f["proprio/q"][()]
        np.testing.assert_allclose(q[:, 0], np.arange(20.0))  # m -> mm
        np.testing.assert_allclose(q[:, 3], 0.01 * np.arange(20))  # theta held from joint_states
        np.testing.assert_allclose(q[:, 4], 0.5)  # 0.4 rad jaw * 1.25
        np.testing.assert_allclose(f["command/q"][:, 4], 1.0)
        assert float(f.attrs["motion_scale"]) == 0.2
        np.testing.assert_array_equal(f["fiducials/ids"][()], [1, 2, 3])
        assert f["camera/right"].attrs["K"][0, 0] == 1400.0
        assert f["camera/left"].attrs["K"][0, 0] == 300.0
        np.testing.assert_allclose(f["camera/right"].attrs["P"][1], [0.0, -1400.0, -540.0, 54000.0])
        assert "P" not in f["camera/left"].attrs
