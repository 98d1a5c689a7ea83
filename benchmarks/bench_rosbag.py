"""Convert synthetic ROS1 bags of growing length; report throughput and peak RSS (child process)."""
import json, resource, subprocess, sys, time
from pathlib import Path
import numpy as np
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # bag writers live with the tests
from rosbag_helpers import ROS1, Msgs, write_bag

MAP = Path(__file__).resolve().parents[1] / "sample_data" / "topic_map.example.toml"

def make(path, seconds, h=480, w=640):
    m = Msgs(ROS1); base = 1_650_000_000_000_000_000; dt = 16_666_667
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    recs = []
    for i in range(int(60 * seconds)):
        t = base + i * dt
        recs.append(("/robot/tip_pose", "geometry_msgs/msg/PoseStamped", t + 7_000_000, m.pose_stamped(t, (0.001 * i, 0, 0))))
        recs.append(("/robot/joint_states", "sensor_msgs/msg/JointState", t, m.joint_state(t - 1000, ["roll", "jaw"], [0.01 * i, 0.4])))
        recs.append(("/robot/setpoint_js", "sensor_msgs/msg/JointState", t, m.joint_state(t + 10, ["x", "y", "z", "roll", "jaw"], [0.001 * i, 0, 0, 0, 0.8])))
    comp = m.compressed(base, img, "jpeg")
    for i in range(int(30 * seconds)):
        t = base + i * 2 * dt
        comp.header = m.header(t)
        recs.append(("/stereo/left/image_raw/compressed", "sensor_msgs/msg/CompressedImage", t, comp))
        recs.append(("/stereo/right/image_raw", "sensor_msgs/msg/Image", t, m.image(t, img, "bgr8")))
        # keep records small in memory: rebuild comp per frame with own header
        comp = m.compressed(t, img, "jpeg") if i == 0 else type(comp)(header=m.header(t + 2 * dt), format=comp.format, data=comp.data)
    recs.append(("/stereo/left/camera_info", "sensor_msgs/msg/CameraInfo", base, m.camera_info(base, np.diag([300.0, 300.0, 1.0]), w, h)))
    for j in range(3):
        recs.append(("/calibration/fiducial_touch", "geometry_msgs/msg/PointStamped", base - 10**9 + j, m.point_stamped(base - 10**9 + j, (0.01 * j, 0, 0), f"fid_{j + 1}")))
    write_bag(path, ROS1, m, recs)

if sys.argv[1] == "make":
    make(Path(sys.argv[2]), float(sys.argv[3]))
elif sys.argv[1] == "child":
    from rcmact_cli.io.rosbag import bag_to_raw, load_topic_map
    bag, out = Path(sys.argv[2]), Path(sys.argv[3])
    t0 = time.perf_counter(); bag_to_raw(bag, load_topic_map(MAP), out); dt = time.perf_counter() - t0
    print(json.dumps({"s": dt, "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
else:
    for sec in map(float, sys.argv[1:]):
        bag = Path(f"/tmp/rbench/b{sec:g}.bag"); out = Path(f"/tmp/rbench/b{sec:g}.h5")
        bag.parent.mkdir(parents=True, exist_ok=True)
        for p in (bag, out):
            p.unlink(missing_ok=True)
        # Bags are built in their own process: Linux keeps ru_maxrss across fork+exec, so a
        # parent that held the messages would inflate the child's peak RSS.
        subprocess.check_call([sys.executable, __file__, "make", str(bag), str(sec)])
        r = json.loads(subprocess.check_output([sys.executable, __file__, "child", str(bag), str(out)]))
        size = bag.stat().st_size / 1e6
        print(f"{sec:g} s episode: bag {size:.0f} MB, {int(30*sec)} frames/camera, convert {r['s']:.2f} s "
              f"({size / r['s']:.0f} MB/s, {sec/r['s']:.1f}x real time), peak RSS {r['maxrss_mb']:.0f} MB")
