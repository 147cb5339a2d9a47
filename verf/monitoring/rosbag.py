"""Reading a recorded run from a ROS 1 bag, a ROS 2 bag or an MCAP file, with ``rosbags`` (pure
Python, no ROS install).

What it reads:

- images: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, mono16) and
  ``sensor_msgs/CompressedImage`` (JPEG / PNG);
- the estimate: ``geometry_msgs/PoseStamped``, ``geometry_msgs/PoseWithCovarianceStamped`` or
  ``nav_msgs/Odometry``;
- the camera: ``sensor_msgs/CameraInfo``.

Conventions: time is each message's ``header.stamp`` (not the bag's receive time). The pose is
read as world_from_cam with the camera in the ROS optical frame (x right, y down, z forward),
which is OpenCV's frame, so no axis change is made; an estimator that publishes its body (base_link)
pose needs ``cam_from_body``. From CameraInfo, K is used when the distortion is zero; otherwise
the images are taken to be rectified (``image_rect``) and the projection matrix P gives fx, fy,
cx, cy, as image_proc does. ROS pixel centres are OpenCV's.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from verf.camera import Intrinsics
from verf.errors import BackendUnavailableError, DatasetError, InvalidImageError, VerfError
from verf.monitoring.tum import pose_from_tum

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry")
INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)


@dataclass
class BagRun:
    """What a bag holds for monitoring: images (uint8 RGB), poses and the camera."""

    image_times: np.ndarray  # (N,) seconds
    images: list  # N arrays (H, W, 3) uint8 RGB
    pose_times: np.ndarray  # (M,) seconds, sorted
    world_from_cam: np.ndarray  # (M, 4, 4)
    intrinsics: Intrinsics | None
    topics: dict = field(default_factory=dict)
    """The topics used: {'image': ..., 'pose': ..., 'camera_info': ...}."""
    notes: list[str] = field(default_factory=list)


def _stamp(msg) -> float:
    st = msg.header.stamp
    return float(st.sec) + 1e-9 * float(st.nanosec)


def _pick(topics: dict, types: tuple, wanted: str | None, what: str, option: str, required: bool = True) -> str | None:
    if wanted is not None:
        if wanted not in topics:
            raise DatasetError(f"topic {wanted!r} is not in the bag; it has: {', '.join(sorted(topics)) or 'no topics'}")
        if topics[wanted] not in types:
            raise DatasetError(f"topic {wanted!r} is {topics[wanted]}, but {what} must be one of {', '.join(types)}")
        return wanted
    cands = sorted(t for t, ty in topics.items() if ty in types)
    if len(cands) == 1:
        return cands[0]
    if not cands:
        if not required:
            return None
        raise DatasetError(f"the bag has no {what} topic (types {', '.join(types)}); its topics: "
                           + ", ".join(f"{t} [{ty}]" for t, ty in sorted(topics.items())))
    raise DatasetError(f"the bag has several {what} topics ({', '.join(cands)}): choose one with {option}")


def decode_image_msg(msg, msgtype: str) -> np.ndarray:
    """A sensor_msgs Image or CompressedImage -> (H, W, 3) uint8 RGB."""
    import cv2

    if msgtype.endswith("CompressedImage"):
        raw = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InvalidImageError(f"cannot decode a CompressedImage (format {msg.format!r})")
        if raw.dtype == np.uint16:
            raw = (raw / 257.0 + 0.5).astype(np.uint8)
        if raw.ndim == 2:
            return cv2.cvtColor(raw, cv2.COLOR_GRAY2RGB)
        return cv2.cvtColor(raw[:, :, :3], cv2.COLOR_BGR2RGB)
    enc = msg.encoding.lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    chans = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3, "mono16": 1, "16uc1": 1}
    if enc not in chans:
        raise InvalidImageError(f"image encoding {msg.encoding!r} is not supported; use one of {', '.join(chans)}")
    c = chans[enc]
    bpp = 2 if enc in ("mono16", "16uc1") else 1
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if h < 1 or w < 1 or step < w * c * bpp or len(data) < h * step:
        raise InvalidImageError(f"image message is truncated or inconsistent: {w}x{h}, step {step}, {len(data)} bytes")
    rows = data[: h * step].reshape(h, step)[:, : w * c * bpp]
    if bpp == 2:
        dt = ">u2" if msg.is_bigendian else "<u2"
        img = (rows.copy().view(dt).reshape(h, w).astype(np.float64) / 257.0 + 0.5).astype(np.uint8)
        return np.repeat(img[:, :, None], 3, axis=2)
    img = rows.reshape(h, w, c)
    if c == 1:
        return np.repeat(img, 3, axis=2)
    if enc.startswith("bgr"):
        img = img[:, :, 2::-1]
    return np.ascontiguousarray(img[:, :, :3])


def pose_msg_to_matrix(msg, msgtype: str, where: str = "") -> np.ndarray:
    """PoseStamped / PoseWithCovarianceStamped / Odometry -> 4x4 (position and orientation as given)."""
    p = msg.pose if msgtype.endswith("PoseStamped") and not msgtype.endswith("CovarianceStamped") else msg.pose.pose
    o, t = p.orientation, p.position
    return pose_from_tum((t.x, t.y, t.z, o.x, o.y, o.z, o.w), where)


def camera_info_to_intrinsics(msg) -> tuple[Intrinsics, str | None]:
    """CameraInfo -> Intrinsics (K when undistorted, else the rectified projection P) and a note."""
    d = np.asarray(getattr(msg, "d", getattr(msg, "D", [])), float)
    K = np.asarray(getattr(msg, "k", getattr(msg, "K", None)), float).reshape(3, 3)
    P = np.asarray(getattr(msg, "p", getattr(msg, "P", np.zeros(12))), float).reshape(3, 4)
    w, h = int(msg.width), int(msg.height)
    if d.size and np.any(np.abs(d) > 1e-12):
        if P[0, 0] <= 0:
            raise DatasetError("CameraInfo has distortion but no projection matrix P: verf needs rectified images")
        return (Intrinsics(P[0, 0], P[1, 1], P[0, 2], P[1, 2], w, h),
                "CameraInfo has non-zero distortion: the images are taken to be rectified and P is used")
    return Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h), None


def read_bag(path: str | os.PathLike, image_topic: str | None = None, pose_topic: str | None = None,
             camera_info_topic: str | None = None) -> BagRun:
    """Read images, poses and the camera from a ROS 1 .bag, a ROS 2 bag folder or an .mcap file.

    A topic left as None is found by type; several candidates are an error that names them.
    """
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise BackendUnavailableError("reading bags needs the rosbags package: pip install rosbags") from None
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"bag not found: {p} (give a ROS 1 .bag, a ROS 2 bag folder with metadata.yaml, or an .mcap file)")
    try:
        reader = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as e:  # rosbags raises its own error types and OSErrors for corrupt files
        raise DatasetError(f"cannot open bag {p}: {type(e).__name__}: {e}") from None
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        t_img = _pick(topics, IMAGE_TYPES, image_topic, "image", "--image-topic")
        t_pose = _pick(topics, POSE_TYPES, pose_topic, "pose", "--pose-topic")
        t_info = _pick(topics, INFO_TYPES, camera_info_topic, "camera info", "--camera-info-topic", required=False)
        conns = [c for c in reader.connections if c.topic in (t_img, t_pose, t_info)]
        img_t, imgs, pose_t, poses, intr, notes = [], [], [], [], None, []
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == t_img:
                img_t.append(_stamp(msg))
                imgs.append(decode_image_msg(msg, conn.msgtype))
            elif conn.topic == t_pose:
                pose_t.append(_stamp(msg))
                poses.append(pose_msg_to_matrix(msg, conn.msgtype, f"{t_pose} at {_stamp(msg):.6f}: "))
            elif intr is None:
                intr, note = camera_info_to_intrinsics(msg)
                if note:
                    notes.append(note)
    except VerfError as e:
        raise type(e)(f"bag {p}: {e}") from None
    except Exception as e:
        raise DatasetError(f"cannot read bag {p}: {type(e).__name__}: {e}") from None
    finally:
        reader.close()
    if not imgs:
        raise DatasetError(f"bag {p}: no messages on the image topic {t_img}")
    if not poses:
        raise DatasetError(f"bag {p}: no messages on the pose topic {t_pose}")
    order_i = np.argsort(img_t, kind="stable")
    order_p = np.argsort(pose_t, kind="stable")
    return BagRun(image_times=np.asarray(img_t)[order_i], images=[imgs[i] for i in order_i],
                  pose_times=np.asarray(pose_t)[order_p], world_from_cam=np.stack(poses)[order_p], intrinsics=intr,
                  topics={"image": t_img, "pose": t_pose, "camera_info": t_info}, notes=notes)
