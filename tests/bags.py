"""ROS 2 bags written with rosbags, for the tests: a rover driving and turning, a camera on it,
colour, depth, camera info, odometry or tf, and /tf_static; `BagSpec` records what went in."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags import rosbag2
from rosbags.typesys import Stores, get_typestore

from crossmaps.shared.geometry import Intrinsics, matrix_to_quaternion, se2_matrix

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
T = TYPESTORE.types
OPTICAL_IN_BODY = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)


def base_T_camera() -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = OPTICAL_IN_BODY
    pose[:3, 3] = (0.2, 0.05, 0.5)
    return pose


def odom_T_base(t_rel: float) -> np.ndarray:
    """A rover driving forward at 0.5 m/s while turning at 0.3 rad/s (exactly interpolable)."""
    return se2_matrix(0.5 * t_rel, 0.1 * t_rel, 0.3 * t_rel)


def header_msg(stamp_s: float, frame_id: str) -> Any:
    sec = math.floor(stamp_s)
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp_s - sec) * 1e9)),
        frame_id=frame_id)


def transform_msg(pose: np.ndarray) -> Any:
    q = matrix_to_quaternion(pose[:3, :3])
    return T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))


def odometry(stamp_s: float, pose: np.ndarray) -> Any:
    q = matrix_to_quaternion(pose[:3, :3])
    vector = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return T["nav_msgs/msg/Odometry"](
        header=header_msg(stamp_s, "odom"), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
                orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])),
            covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=vector, angular=vector),
            covariance=np.zeros(36)))


def path_msg(stamp_s: float, keyframes: list[tuple[float, np.ndarray]]) -> Any:
    """A nav_msgs/Path in "map" of (stamp, map <- base) keyframes."""
    poses = []
    for keyframe_s, pose in keyframes:
        q = matrix_to_quaternion(pose[:3, :3])
        poses.append(T["geometry_msgs/msg/PoseStamped"](
            header=header_msg(keyframe_s, "map"), pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
                orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))))
    return T["nav_msgs/msg/Path"](header=header_msg(stamp_s, "map"), poses=poses)


@dataclass
class BagSpec:
    """What a test bag holds, and so what the source must give back."""

    frames: int = 4
    period_s: float = 0.2
    t0_s: float = 1000.013
    rgb: str = "rgb8"  # rgb8 | bgr8 | jpeg
    depth: str = "16UC1"  # 16UC1 | 32FC1
    pad_bytes: int = 0
    pose: str = "odom"  # odom | tf
    odom_until_s: float | None = None
    static_tf: bool = True
    drop_depth: tuple[int, ...] = ()
    extra_depth: bool = True
    width: int = 32
    height: int = 24
    k: tuple[float, ...] = (30.0, 0.0, 15.5, 0.0, 31.0, 11.5, 0.0, 0.0, 1.0)
    d: tuple[float, ...] = (0.1, -0.05, 0.001, 0.002, 0.0)
    map_T_odom: list[tuple[float, np.ndarray]] = field(default_factory=list)
    """SLAM's map -> odom on /tf: (stamp, pose)."""
    paths: list[tuple[float, list[tuple[float, np.ndarray]]]] = field(default_factory=list)
    """nav_msgs/Path messages on /map_path: (stamp, [(keyframe stamp, map <- base)])."""
    rgb_images: list[np.ndarray] = field(default_factory=list)
    depth_m: list[np.ndarray] = field(default_factory=list)
    stamps_s: list[float] = field(default_factory=list)


def write_bag(path: Path, spec: BagSpec) -> BagSpec:
    rng = np.random.default_rng(11)
    Image, CompressedImage = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CompressedImage"]
    h, w = spec.height, spec.width
    with rosbag2.Writer(path, version=9) as writer:
        def connection(topic: str, msgtype: str) -> Any:
            return writer.add_connection(topic, msgtype, typestore=TYPESTORE)

        rgb_topic = ("/camera/color/image_raw/compressed" if spec.rgb == "jpeg"
                     else "/camera/color/image_raw")
        rgb_conn = connection(rgb_topic, CompressedImage.__msgtype__ if spec.rgb == "jpeg"
                              else Image.__msgtype__)
        depth_conn = connection("/camera/aligned_depth_to_color/image_raw", Image.__msgtype__)
        info_conn = connection("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo")
        messages: list[tuple[float, Any, Any]] = []
        for i in range(spec.frames):
            stamp = spec.t0_s + i * spec.period_s
            spec.stamps_s.append(stamp)
            header = header_msg(stamp, "camera_color_optical_frame")
            rgb = np.zeros((h, w, 3), np.uint8)
            rgb[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
            rgb[..., 1] = np.linspace(0, 255, h, dtype=np.uint8)[:, None]
            rgb[..., 2] = 40 * i
            spec.rgb_images.append(rgb)
            if spec.rgb == "jpeg":
                data = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1]
                msg = CompressedImage(header=header, format="rgb8; jpeg compressed bgr8",
                                      data=data.reshape(-1))
            else:
                pixels = rgb if spec.rgb == "rgb8" else rgb[:, :, ::-1]
                rows = np.zeros((h, w * 3 + spec.pad_bytes), np.uint8)
                rows[:, :w * 3] = pixels.reshape(h, -1)
                msg = Image(header=header, height=h, width=w, encoding=spec.rgb, is_bigendian=0,
                            step=w * 3 + spec.pad_bytes, data=rows.reshape(-1))
            messages.append((stamp, rgb_conn, msg))
            raw_mm = rng.integers(300, 6000, (h, w)).astype(np.uint16)
            raw_mm[rng.random((h, w)) < 0.1] = 0
            depth = np.where(raw_mm > 0, raw_mm / 1000.0, np.nan).astype(np.float32)
            spec.depth_m.append(depth)
            if i not in spec.drop_depth:
                depth_stamp = stamp + 0.004 * (1 if i % 2 else -1)
                if spec.depth == "16UC1":
                    data, step = raw_mm.view(np.uint8).reshape(-1), w * 2
                else:
                    data, step = np.nan_to_num(depth, nan=0.0).view(np.uint8).reshape(-1), w * 4
                messages.append((depth_stamp, depth_conn, Image(
                    header=header_msg(depth_stamp, "camera_color_optical_frame"), height=h,
                    width=w, encoding=spec.depth, is_bigendian=0, step=step, data=data)))
            messages.append((stamp, info_conn, T["sensor_msgs/msg/CameraInfo"](
                header=header, height=h, width=w, distortion_model="plumb_bob",
                d=np.array(spec.d), k=np.array(spec.k), r=np.eye(3).reshape(-1),
                p=np.zeros(12), binning_x=0, binning_y=0,
                roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0,
                                                          width=0, do_rectify=False))))
        if spec.extra_depth:  # a depth image no colour frame can pair with
            late = spec.stamps_s[-1] + spec.period_s / 2
            messages.append((late, depth_conn, Image(
                header=header_msg(late, "camera_color_optical_frame"), height=h, width=w,
                encoding="16UC1", is_bigendian=0, step=w * 2,
                data=np.zeros(h * w * 2, np.uint8))))
        end = spec.stamps_s[-1] + 0.2
        pose_conn = connection("/odom", "nav_msgs/msg/Odometry") if spec.pose == "odom" else \
            connection("/tf", "tf2_msgs/msg/TFMessage")
        for k in itertools.count():
            stamp = spec.t0_s - 0.063 + 0.05 * k
            if stamp > end or (spec.odom_until_s is not None and stamp > spec.odom_until_s):
                break
            pose = odom_T_base(stamp - spec.t0_s)
            if spec.pose == "odom":
                msg = odometry(stamp, pose)
            else:
                msg = T["tf2_msgs/msg/TFMessage"](transforms=[
                    T["geometry_msgs/msg/TransformStamped"](
                        header=header_msg(stamp, "odom"), child_frame_id="base_link",
                        transform=transform_msg(pose))])
            messages.append((stamp, pose_conn, msg))
        if spec.map_T_odom:
            tf_conn = (pose_conn if spec.pose == "tf"
                       else connection("/tf", "tf2_msgs/msg/TFMessage"))
            for stamp, pose in spec.map_T_odom:
                messages.append((stamp, tf_conn, T["tf2_msgs/msg/TFMessage"](transforms=[
                    T["geometry_msgs/msg/TransformStamped"](
                        header=header_msg(stamp, "map"), child_frame_id="odom",
                        transform=transform_msg(pose))])))
        if spec.paths:
            path_conn = connection("/map_path", "nav_msgs/msg/Path")
            for stamp, keyframes in spec.paths:
                messages.append((stamp, path_conn, path_msg(stamp, keyframes)))
        if spec.static_tf:
            static_conn = connection("/tf_static", "tf2_msgs/msg/TFMessage")
            messages.append((spec.t0_s - 1.0, static_conn, T["tf2_msgs/msg/TFMessage"](
                transforms=[T["geometry_msgs/msg/TransformStamped"](
                    header=header_msg(spec.t0_s - 1.0, "base_link"),
                    child_frame_id="camera_color_optical_frame",
                    transform=transform_msg(base_T_camera()))])))
        for stamp, conn, msg in sorted(messages, key=lambda m: m[0]):
            receive_ns = round((stamp + 0.002) * 1e9)
            writer.write(conn, receive_ns, TYPESTORE.serialize_cdr(msg, conn.msgtype))
    return spec


def expected_pose(spec: BagSpec, stamp: float) -> np.ndarray:
    return odom_T_base(stamp - spec.t0_s) @ base_T_camera()


def assert_frames_match_bag(frames: list[Any], spec: BagSpec) -> None:
    """Each source frame carries the image, depth, intrinsics and pose written for it."""
    for frame, stamp, rgb, depth in zip(frames, spec.stamps_s, spec.rgb_images, spec.depth_m,
                                        strict=True):
        assert frame.stamp_s == pytest.approx(stamp, abs=1e-9)
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_allclose(frame.depth_m, depth, rtol=1e-6, equal_nan=True)
        assert frame.depth_units_per_m == 1000.0
        assert frame.intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, 32, 24, spec.d)
        np.testing.assert_allclose(frame.odom_T_camera, expected_pose(spec, stamp), atol=1e-6)
