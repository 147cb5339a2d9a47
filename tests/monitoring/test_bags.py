"""A ROS 2 bag, an MCAP file and a ROS 1 bag, written with rosbags' own writers, read back end to end
through `verf monitor`: association, frame conventions and verdicts against known poses."""

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags")

from rosbags.typesys import Stores, get_typestore  # noqa: E402

from verf.cli import main  # noqa: E402
from verf.errors import DatasetError, InvalidImageError  # noqa: E402
from verf.monitoring.rosbag import decode_image_msg, read_bag  # noqa: E402
from verf.monitoring.tum import rotation_to_quat  # noqa: E402
from verf.scenes import build_scene  # noqa: E402

T0 = 1700000000.0  # a realistic epoch time: float precision of stamps matters
N = 6
EPS = 0.05


@pytest.fixture(scope="module")
def recording():
    """Six frames of the tiny scene: true poses, images, estimates (frame 3 is 3 epsilon off, frame 5 has none)."""
    scene = build_scene("tiny")
    rng = np.random.default_rng(3)
    truth = scene.views[:N]
    images = [(scene.sensor_image(T, rng) * 255 + 0.5).astype(np.uint8) for T in truth]
    est = truth.copy()
    est[3, :3, 3] += 3 * EPS * np.array([0.6, 0.0, 0.8])
    img_t = T0 + 0.1 * np.arange(N)
    pose_t = img_t[:5] + 0.004
    pose_t = np.append(pose_t, img_t[5] + 0.05)  # too far from frame 5 for the 0.02 s tolerance
    return dict(scene=scene, truth=truth, images=images, est=est, img_t=img_t, pose_t=pose_t)


def _time(ts, t):
    sec = int(np.floor(t))
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))


def _header(ts, t, frame, ros1=False):
    H = ts.types["std_msgs/msg/Header"]
    if ros1:
        return H(seq=0, stamp=_time(ts, t), frame_id=frame)
    return H(stamp=_time(ts, t), frame_id=frame)


def _pose(ts, T):
    q = rotation_to_quat(T[:3, :3])
    P = ts.types["geometry_msgs/msg/Pose"]
    return P(position=ts.types["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
             orientation=ts.types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))


def _messages(ts, rec, image_type, pose_type, ros1=False, world_from_body=None):
    """(topic, msgtype, time, message) of the recording, in time order."""
    K = rec["scene"].intrinsics
    poses = rec["est"] if world_from_body is None else world_from_body
    out = []
    kw = {"D": np.zeros(5), "K": K.K.reshape(-1), "R": np.eye(3).reshape(-1),
          "P": np.hstack([K.K, np.zeros((3, 1))]).reshape(-1)} if ros1 else \
         {"d": np.zeros(5), "k": K.K.reshape(-1), "r": np.eye(3).reshape(-1),
          "p": np.hstack([K.K, np.zeros((3, 1))]).reshape(-1)}
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    info = ts.types["sensor_msgs/msg/CameraInfo"](header=_header(ts, rec["img_t"][0] - 0.01, "cam", ros1), height=K.height,
                                                  width=K.width, distortion_model="plumb_bob", binning_x=0, binning_y=0,
                                                  roi=roi, **kw)
    out.append(("/cam/camera_info", "sensor_msgs/msg/CameraInfo", rec["img_t"][0] - 0.01, info))
    for i in range(N):
        t, img = rec["img_t"][i], rec["images"][i]
        if image_type == "Image":
            bgr = ros1
            data = np.ascontiguousarray(img[:, :, ::-1] if bgr else img).reshape(-1)
            msg = ts.types["sensor_msgs/msg/Image"](header=_header(ts, t, "cam_optical", ros1), height=img.shape[0],
                                                    width=img.shape[1], encoding="bgr8" if bgr else "rgb8",
                                                    is_bigendian=0, step=img.shape[1] * 3, data=data)
            out.append(("/cam/image_raw", "sensor_msgs/msg/Image", t, msg))
        else:
            import cv2

            ok, buf = cv2.imencode(".png", img[:, :, ::-1])
            msg = ts.types["sensor_msgs/msg/CompressedImage"](header=_header(ts, t, "cam_optical", ros1), format="png",
                                                              data=np.frombuffer(buf.tobytes(), np.uint8))
            out.append(("/cam/image_raw/compressed", "sensor_msgs/msg/CompressedImage", t, msg))
    for t, T in zip(rec["pose_t"], poses):
        h = _header(ts, t, "map", ros1)
        if pose_type == "PoseStamped":
            msg = ts.types["geometry_msgs/msg/PoseStamped"](header=h, pose=_pose(ts, T))
        else:
            cov = ts.types["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(ts, T), covariance=np.zeros(36))
            if pose_type == "Odometry":
                tw = ts.types["geometry_msgs/msg/TwistWithCovariance"](
                    twist=ts.types["geometry_msgs/msg/Twist"](linear=ts.types["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
                                                              angular=ts.types["geometry_msgs/msg/Vector3"](x=0, y=0, z=0)),
                    covariance=np.zeros(36))
                msg = ts.types["nav_msgs/msg/Odometry"](header=h, child_frame_id="cam_optical", pose=cov, twist=tw)
            else:
                msg = ts.types["geometry_msgs/msg/PoseWithCovarianceStamped"](header=h, pose=cov)
        out.append(("/estimator/pose", f"{'nav_msgs' if pose_type == 'Odometry' else 'geometry_msgs'}/msg/{pose_type}", t, msg))
    out.sort(key=lambda x: x[2])
    return out


def write_ros2(path: Path, msgs, storage: str):
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for topic, typ, t, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], int(t * 1e9), ts.serialize_cdr(msg, typ))


def write_ros1(path: Path, msgs):
    from rosbags.rosbag1 import Writer

    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as w:
        conns = {}
        for topic, typ, t, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], int(t * 1e9), ts.serialize_ros1(msg, typ))


def strict_lines(path: Path):
    def bad(x):
        raise ValueError(f"non-strict JSON constant {x}")

    return [json.loads(line, parse_constant=bad) for line in path.read_text().splitlines()]


def check_run(out: Path, rec, rc: int):
    assert rc == 2  # frame 3 is 3 epsilon off and --k 1 --n 1 alerts on it
    frames = strict_lines(out / "frames.jsonl")
    assert [f["index"] for f in frames] == list(range(N))
    assert [f["status"] for f in frames] == ["checked"] * 5 + ["no-estimate"]
    assert "no estimate within 0.02 s" in frames[5]["reason"]
    for i in range(5):  # the estimate read back is the one written, as world_from_cam
        np.testing.assert_allclose(frames[i]["position_est"], rec["est"][i][:3, 3], atol=1e-9)
        assert abs(frames[i]["timestamp"] - rec["img_t"][i]) < 1e-6
    assert [f["decision"] for f in frames[:5]] == ["accept", "accept", "accept", "reject", "accept"]
    assert frames[3]["alert"] and "alert-raised" in frames[3]["events"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_without_estimate"] == 1 and summary["frames_checked"] == 5
    assert summary["alert_spans"][0]["first_frame"] == 3
    K = rec["scene"].intrinsics
    assert summary["intrinsics"] == pytest.approx(K.to_dict())
    assert (out / "timeline.png").stat().st_size > 10_000 and (out / "frames.csv").is_file()
    assert "Alerts" in (out / "report.md").read_text()


ARGS = ["--map", "builtin:tiny", "--epsilon", str(EPS), "--workers", "1", "--k", "1", "--n", "1", "--m", "1"]


def test_ros2_bag_end_to_end(tmp_path, recording):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    bag = tmp_path / "run_ros2"
    write_ros2(bag, _messages(ts, recording, "Image", "PoseStamped"), "sqlite3")
    rc = main(["monitor", str(tmp_path / "out"), "--bag", str(bag), *ARGS])
    check_run(tmp_path / "out", recording, rc)


def test_mcap_end_to_end_with_body_poses(tmp_path, recording):
    """An .mcap file (CompressedImage, Odometry) whose estimator publishes the body pose."""
    from verf.poses import axis_angle, make_pose

    ts = get_typestore(Stores.ROS2_HUMBLE)
    cam_from_body = make_pose(axis_angle(np.array([0.3, -1.0, 0.2]) / np.linalg.norm([0.3, -1.0, 0.2]), 1.1),
                              np.array([0.05, -0.1, 0.2]))
    world_from_body = np.stack([T @ cam_from_body for T in recording["est"]])
    folder = tmp_path / "run_mcap"
    write_ros2(folder, _messages(ts, recording, "CompressedImage", "Odometry", world_from_body=world_from_body), "mcap")
    mcap_file = next(folder.glob("*.mcap"))
    spec = " ".join(f"{v:.17g}" for v in cam_from_body.reshape(-1))
    rc = main(["monitor", str(tmp_path / "out"), "--bag", str(mcap_file), "--cam-from-body", spec, *ARGS])
    check_run(tmp_path / "out", recording, rc)


def test_ros1_bag_end_to_end(tmp_path, recording):
    ts = get_typestore(Stores.ROS1_NOETIC)
    bag = tmp_path / "run.bag"
    write_ros1(bag, _messages(ts, recording, "Image", "PoseWithCovarianceStamped", ros1=True))
    rc = main(["monitor", str(tmp_path / "out"), "--bag", str(bag), *ARGS])
    check_run(tmp_path / "out", recording, rc)


def test_bag_reader_topics_and_errors(tmp_path, recording):
    ts = get_typestore(Stores.ROS2_HUMBLE)
    msgs = _messages(ts, recording, "Image", "PoseStamped")
    msgs.append(("/other/pose", "geometry_msgs/msg/PoseStamped", T0, msgs[-1][3]))
    bag = tmp_path / "two_poses"
    write_ros2(bag, sorted(msgs, key=lambda m: m[2]), "sqlite3")
    with pytest.raises(DatasetError, match="several pose topics.*--pose-topic"):
        read_bag(bag)
    b = read_bag(bag, pose_topic="/estimator/pose")
    assert b.topics == {"image": "/cam/image_raw", "pose": "/estimator/pose", "camera_info": "/cam/camera_info"}
    assert len(b.images) == N and len(b.pose_times) == N
    np.testing.assert_array_equal(b.images[2], recording["images"][2])  # rgb8 decoded without a channel swap
    with pytest.raises(DatasetError, match="not in the bag"):
        read_bag(bag, image_topic="/nope")
    with pytest.raises(DatasetError, match="not found"):
        read_bag(tmp_path / "missing.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(DatasetError, match="cannot open bag"):
        read_bag(tmp_path / "junk.mcap")


def test_image_encodings():
    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image = ts.types["sensor_msgs/msg/Image"]
    h = _header(ts, 0.0, "cam")
    rgb = np.arange(4 * 3 * 3, dtype=np.uint8).reshape(4, 3, 3)
    padded = np.zeros((4, 12), np.uint8)  # rows padded to a 12-byte step
    padded[:, :9] = rgb[:, :, ::-1].reshape(4, 9)
    m = Image(header=h, height=4, width=3, encoding="bgr8", is_bigendian=0, step=12, data=padded.reshape(-1))
    np.testing.assert_array_equal(decode_image_msg(m, "sensor_msgs/msg/Image"), rgb)
    mono16 = np.array([[0, 65535], [257, 514]], dtype="<u2")
    m = Image(header=h, height=2, width=2, encoding="mono16", is_bigendian=0, step=4, data=mono16.view(np.uint8).reshape(-1))
    np.testing.assert_array_equal(decode_image_msg(m, "sensor_msgs/msg/Image")[:, :, 0], [[0, 255], [1, 2]])
    with pytest.raises(InvalidImageError, match="encoding"):
        decode_image_msg(Image(header=h, height=1, width=1, encoding="yuv422", is_bigendian=0, step=2,
                               data=np.zeros(2, np.uint8)), "sensor_msgs/msg/Image")
    with pytest.raises(InvalidImageError, match="truncated"):
        decode_image_msg(Image(header=h, height=4, width=3, encoding="rgb8", is_bigendian=0, step=9,
                               data=np.zeros(10, np.uint8)), "sensor_msgs/msg/Image")


def test_bag_frames_undistorted_with_the_intrinsics_given(tmp_path, recording):
    """--intrinsics with OpenCV distortion in place of the bag's CameraInfo: the bag's raw frames are undistorted onto
    the pinhole camera, one at a time; without distortion they are the decoded frames as they are."""
    from verf.datasets.transforms_json import undistort
    from verf.monitoring.recorded import bag_run

    ts = get_typestore(Stores.ROS2_HUMBLE)
    bag = tmp_path / "run_ros2"
    write_ros2(bag, _messages(ts, recording, "Image", "PoseStamped"), "sqlite3")
    K = recording["scene"].intrinsics
    dist = np.array([-0.2, 0.05, 0.0, 0.001, 0.0])
    raw = recording["images"][2].astype(np.float32) / 255.0
    run = bag_run(bag, K, EPS, "builtin:tiny", 0.02, distortion=dist)
    got = run.images.load(2)
    np.testing.assert_array_equal(got, undistort(raw, K, dist))
    assert np.abs(got - raw).max() > 0.1  # the undistortion moved the picture
    np.testing.assert_array_equal(bag_run(bag, K, EPS, "builtin:tiny", 0.02).images.load(2), raw)
