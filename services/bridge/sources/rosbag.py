"""`rosbag:PATH`: RGB-D frames from a ROS 2 bag (or ROS 1 .bag), read without ROS by `rosbags`.

Topics (each an option; unset, a well-known name is tried, then the only topic of its type):
colour `sensor_msgs/msg/Image` (rgb8, bgr8, rgba8, bgra8, mono8) or `CompressedImage` (JPEG/PNG);
depth `sensor_msgs/msg/Image` 16UC1 (millimetres) or 32FC1 (metres), registered to the colour
camera (same size and intrinsics, e.g. /camera/aligned_depth_to_color/image_raw);
`sensor_msgs/msg/CameraInfo` (K -> fx fy cx cy, D -> distortion), unless fx..cy are given.

Pose of the camera optical frame in odom at the colour stamp (REP 105), one of:
- odom (`pose_source="odom"`): `nav_msgs/msg/Odometry` gives odom <- base (header.frame_id <-
  child_frame_id), composed with the static base <- camera transform from /tf_static;
- tf (`pose_source="tf"`): the chain odom <- ... <- camera through /tf and /tf_static.
`"auto"` takes odom when an Odometry topic exists, else /tf. Where /tf_static lacks the camera,
`base_T_camera` (16 floats, row-major, base <- camera optical) fills in. Dynamic transforms are
interpolated between the samples either side within `max_pose_gap_s`; nothing is extrapolated.

Colour and depth pair one-to-one by header stamp, nearest within `pair_slop_s`. Frames without a
partner, a pose or camera info are counted in `stats()` and skipped, never guessed. Stamps are the
header stamps (sensor time), not the bag's receive times.

Corrections: SLAM's map -> odom on /tf (`map_frame` <- the odom frame) rides on the first frame
at or after its stamp as a correction valid from that stamp on (the newest one when several came
in between, and only when it moved by more than `correction_min_change_m` / `_rad`); a
`path_topic` (`nav_msgs/msg/Path`: RTAB-Map's mapPath, any optimiser's keyframes in the map
frame) rides likewise as a trajectory correction: each keyframe's map <- base times the inverse
of the rover's odometry at its stamp (`path_trajectory`) is the map <- odom there. Keyframes
whose odometry the bag does not have are counted (`path_poses_without_odometry`).
"""

from __future__ import annotations

import bisect
import collections
import itertools
import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from crossmaps.services.bridge.sources.base import (
    FrameSource,
    PoseTrack,
    SourceError,
    SourceFrame,
    check_gap_s,
    register_source,
)
from crossmaps.shared.geometry import (
    FLOAT_METRES_UNITS_PER_M,
    ROS_16UC1_UNITS_PER_M,
    GeometryError,
    Intrinsics,
    decode_depth,
    pose_matrix,
    validate_pose,
)

try:
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore
except ImportError as exc:  # the rover installs the bridge extra for bags
    raise SourceError("the rosbag source needs rosbags: pip install 'crossmaps[bridge]'") from exc

logger = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ODOMETRY = "nav_msgs/msg/Odometry"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
PATH = "nav_msgs/msg/Path"

_RGB_DEFAULTS = ("/camera/color/image_raw", "/camera/color/image_raw/compressed",
                 "/camera/rgb/image_raw", "/camera/image_raw")
_DEPTH_DEFAULTS = ("/camera/aligned_depth_to_color/image_raw",
                   "/camera/depth_registered/image_raw", "/camera/depth_registered/image_rect")
_ODOM_DEFAULTS = ("/odom", "/odometry/filtered")
_MAX_TF_CHAIN = 64
_MAX_PENDING = 256
_MAX_PENDING_CORRECTIONS = 4096


@dataclass(frozen=True)
class RosbagSourceConfig:
    """Options of `rosbag:PATH`."""

    rgb_topic: str | None = None
    depth_topic: str | None = None
    camera_info_topic: str | None = None
    odom_topic: str | None = None
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    pose_source: str = "auto"
    """"odom", "tf" or "auto" (odom when an Odometry topic exists, else tf)."""
    odom_frame: str | None = None
    """Default: the Odometry header's frame_id (odom mode), "odom" (tf mode)."""
    base_frame: str | None = None
    """Frame `base_T_camera` hangs from. Default: the Odometry child_frame_id, else "base_link"."""
    camera_frame: str | None = None
    """Camera optical frame. Default: the colour image's header frame_id."""
    base_T_camera: tuple[float, ...] | None = None
    """16 floats, row-major: base <- camera optical, used where /tf_static lacks the camera."""
    pair_slop_s: float = 0.02
    max_pose_gap_s: float = 0.1
    interpolate_pose: bool = True
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    distortion: tuple[float, ...] = ()
    """With fx..cy, which replace CameraInfo."""
    float_depth_units_per_m: float = 1000.0
    """Wire depth scale for 32FC1 depth (16UC1 keeps its millimetres)."""
    typestore: str = "ros2_jazzy"
    """rosbags typestore for bags without embedded message definitions ("ros2_humble", ...)."""
    map_frame: str = "map"
    """map <- odom on /tf becomes corrections valid from their stamps."""
    correction_min_change_m: float = 0.005
    correction_min_change_rad: float = 0.002
    path_topic: str | None = None
    """A nav_msgs/msg/Path of corrected keyframes (the map frame <- `path_frame`): trajectory
    corrections."""
    path_frame: str | None = None
    """The frame the path's poses place. Default: the base frame."""

    def __post_init__(self) -> None:
        if not (self.correction_min_change_m >= 0 and self.correction_min_change_rad >= 0):
            raise SourceError("correction_min_change_m and _rad must be >= 0")
        check_gap_s(self.pair_slop_s, "pair_slop_s")
        check_gap_s(self.max_pose_gap_s, "max_pose_gap_s")
        if self.pose_source not in ("auto", "odom", "tf"):
            raise SourceError("pose_source must be 'auto', 'odom' or 'tf'")
        given = [v is not None for v in (self.fx, self.fy, self.cx, self.cy)]
        if any(given) and not all(given):
            raise SourceError("rosbag source: give all of fx, fy, cx, cy or none of them")
        if not self.float_depth_units_per_m > 0:
            raise SourceError("float_depth_units_per_m must be positive")
        if self.base_T_camera is not None:
            try:
                validate_pose(np.asarray(self.base_T_camera, np.float64).reshape(4, 4))
            except (GeometryError, ValueError) as exc:
                raise SourceError(f"base_T_camera must be a rigid 4x4, row-major: {exc}") from exc


def stamp_of(header: Any) -> float:
    """Seconds of a std_msgs/Header stamp."""
    return float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9


def _frame_id(name: str) -> str:
    return name.lstrip("/")  # ROS 1 bags spell "/odom"; tf2 drops the slash


def _transform_matrix(transform: Any) -> NDArray[np.float64]:
    t, q = transform.translation, transform.rotation
    return pose_matrix((t.x, t.y, t.z), (q.x, q.y, q.z, q.w))


def _rows(msg: Any, bytes_per_pixel: int) -> NDArray[np.uint8]:
    """The image's pixel bytes as height x (width * bytes_per_pixel), row padding removed."""
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * bytes_per_pixel
    data = np.asarray(msg.data, np.uint8).reshape(-1)
    if height <= 0 or width <= 0 or step < row_bytes or data.size < step * height:
        raise SourceError(f"image {width}x{height} step {step} holds {data.size} bytes")
    return data[:step * height].reshape(height, step)[:, :row_bytes]


def image_to_rgb(msg: Any) -> NDArray[np.uint8]:
    """H x W x 3 RGB from a sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8)."""
    encoding = str(msg.encoding).lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}
    if encoding not in channels:
        raise SourceError(f"colour encoding {msg.encoding!r} not supported")
    pixels = _rows(msg, channels[encoding]).reshape(int(msg.height), int(msg.width), -1)
    if pixels.shape[2] == 1:
        return np.ascontiguousarray(np.repeat(pixels, 3, axis=2))
    if encoding in ("bgr8", "bgra8", "8uc3"):  # 8UC3 is OpenCV's order: BGR
        return np.ascontiguousarray(pixels[:, :, 2::-1])
    return np.ascontiguousarray(pixels[:, :, :3])


def compressed_to_rgb(msg: Any) -> NDArray[np.uint8]:
    """H x W x 3 RGB from a sensor_msgs/CompressedImage (JPEG or PNG)."""
    image = cv2.imdecode(np.asarray(msg.data, np.uint8).reshape(-1), cv2.IMREAD_COLOR)
    if image is None:
        raise SourceError(f"compressed image ({msg.format!r}) does not decode")
    return np.ascontiguousarray(image[:, :, ::-1])


def image_to_depth_m(msg: Any) -> tuple[NDArray[np.float32], float | None]:
    """Metric depth (NaN = no reading) and the recording's own units per metre (None for float
    metres) from a sensor_msgs/Image in 16UC1/mono16 (millimetres) or 32FC1 (metres)."""
    encoding = str(msg.encoding).upper()
    order = ">" if msg.is_bigendian else "<"
    if encoding in ("16UC1", "MONO16"):
        raw = _rows(msg, 2).copy().view(f"{order}u2").astype(np.uint16)
        return decode_depth(raw, ROS_16UC1_UNITS_PER_M), ROS_16UC1_UNITS_PER_M
    if encoding == "32FC1":
        raw = _rows(msg, 4).copy().view(f"{order}f4").astype(np.float32)
        return decode_depth(raw, FLOAT_METRES_UNITS_PER_M), None
    raise SourceError(f"depth encoding {msg.encoding!r} not supported (16UC1 or 32FC1)")


def camera_info_intrinsics(msg: Any) -> Intrinsics:
    """Intrinsics of a sensor_msgs/CameraInfo (K -> fx fy cx cy, D -> distortion); raises
    GeometryError (unusable values) or IndexError (K too short)."""
    k = [float(v) for v in msg.k]
    return Intrinsics(fx=k[0], fy=k[4], cx=k[2], cy=k[5], width=int(msg.width),
                      height=int(msg.height), distortion=tuple(float(v) for v in msg.d))


class TfTree:
    """Static and stamped transforms parent <- child; looks up chains at a stamp.

    `max_samples_per_link` bounds the stamped samples kept per link (the oldest received go
    first), for live streams that never end; None keeps every sample (a bag is read once).
    """

    def __init__(self, max_samples_per_link: int | None = None) -> None:
        if max_samples_per_link is not None and max_samples_per_link < 2:
            raise SourceError("max_samples_per_link must be >= 2 (interpolation needs two)")
        self.max_samples_per_link = max_samples_per_link
        self._static: dict[str, tuple[str, NDArray[np.float64]]] = {}
        self._samples: dict[str, tuple[str, list[float], list[NDArray[np.float64]]]] = {}
        self._tracks: dict[str, tuple[str, PoseTrack]] = {}

    def _parent_ok(self, parent: str, child: str) -> bool:
        known = self._static.get(child, self._samples.get(child))
        if known is not None and known[0] != parent:
            logger.warning("tf: %s already hangs from %s, ignoring %s -> %s", child, known[0],
                           parent, child)
            return False
        return parent != child

    def add_static(self, parent: str, child: str, parent_T_child: NDArray[np.float64]) -> None:
        if child not in self._samples and self._parent_ok(parent, child):
            self._static[child] = (parent, parent_T_child)

    def add_stamped(self, parent: str, child: str, stamp_s: float,
                    parent_T_child: NDArray[np.float64]) -> None:
        if child in self._static or not self._parent_ok(parent, child):
            return
        entry = self._samples.setdefault(child, (parent, [], []))
        entry[1].append(stamp_s)
        entry[2].append(parent_T_child)
        if self.max_samples_per_link is not None and len(entry[1]) > self.max_samples_per_link:
            del entry[1][0], entry[2][0]
        self._tracks.pop(child, None)

    def has_stamped(self) -> bool:
        return bool(self._samples)

    def _track(self, child: str) -> tuple[str, PoseTrack] | None:
        if child not in self._tracks and child in self._samples:
            parent, stamps, poses = self._samples[child]
            self._tracks[child] = (parent, PoseTrack.from_matrices(stamps, poses))
        return self._tracks.get(child)

    def lookup(self, target: str, source: str, stamp_s: float, max_gap_s: float,
               interpolate: bool = True) -> NDArray[np.float64] | None:
        """target <- source at stamp_s, or None where the chain is broken or a stamped link has
        no sample within max_gap_s."""
        frame, target_T_frame = source, np.eye(4)
        for _ in range(_MAX_TF_CHAIN):
            if frame == target:
                return target_T_frame
            if frame in self._static:
                parent, parent_T_frame = self._static[frame]
            else:
                tracked = self._track(frame)
                if tracked is None:
                    return None
                parent, track = tracked
                pose = track.at(stamp_s, max_gap_s, interpolate)
                if pose is None:
                    return None
                parent_T_frame = pose
            target_T_frame = parent_T_frame @ target_T_frame
            frame = parent
        return None


def path_trajectory(msg: Any, odom_T_path_frame: Callable[[float], NDArray[np.float64] | None]
                    ) -> tuple[tuple[tuple[float, NDArray[np.float64]], ...], int]:
    """A nav_msgs/Path of keyframes (map <- frame at each pose's stamp) as map <- odom at
    strictly increasing stamps: map <- frame times the inverse of odom <- frame there. Returns
    the trajectory and how many poses were left out (no odometry at the stamp, a stamp not
    after the previous one, a pose that is not rigid)."""
    out: list[tuple[float, NDArray[np.float64]]] = []
    skipped = 0
    for stamped in msg.poses:
        stamp = stamp_of(stamped.header)
        if out and not stamp > out[-1][0]:
            skipped += 1
            continue
        p, q = stamped.pose.position, stamped.pose.orientation
        try:
            map_T_frame = pose_matrix((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
        except GeometryError:
            skipped += 1
            continue
        odom_T_frame = odom_T_path_frame(stamp)
        if odom_T_frame is None:
            skipped += 1
            continue
        out.append((stamp, map_T_frame @ np.linalg.inv(odom_T_frame)))
    return tuple(out), skipped


class CorrectionFeed:
    """SLAM's corrections waiting for frames: map <- odom samples and trajectories, each handed
    to the first frame at or after its stamp (the newest of several; a correction only when it
    moved by more than the minimum change since the last one handed out). A bag fills it once
    and `rewind`s it for each pass; a live source adds as samples arrive."""

    def __init__(self, min_change_m: float, min_change_rad: float) -> None:
        self.min_change_m = min_change_m
        self.min_change_rad = min_change_rad
        self._corrections: list[tuple[float, NDArray[np.float64]]] = []
        self._trajectories: list[tuple[float, tuple[tuple[float, NDArray[np.float64]], ...]]] = []
        self._kept: tuple[list, list] | None = None
        self._emitted: NDArray[np.float64] | None = None

    def add_correction(self, stamp_s: float, map_T_odom: NDArray[np.float64]) -> None:
        bisect.insort(self._corrections, (stamp_s, map_T_odom), key=lambda entry: entry[0])
        if self._kept is None and len(self._corrections) > _MAX_PENDING_CORRECTIONS:
            del self._corrections[0]  # live: a frame would take a newer one anyway

    def add_trajectory(self, stamp_s: float,
                       trajectory: tuple[tuple[float, NDArray[np.float64]], ...]) -> None:
        if trajectory:
            bisect.insort(self._trajectories, (stamp_s, trajectory), key=lambda entry: entry[0])
            if self._kept is None and len(self._trajectories) > _MAX_PENDING_CORRECTIONS:
                del self._trajectories[0]

    def keep(self) -> None:
        """Remember what is queued now, for `rewind` (a bag read once, iterated many times)."""
        self._kept = (list(self._corrections), list(self._trajectories))

    def rewind(self) -> None:
        if self._kept is not None:
            self._corrections, self._trajectories = list(self._kept[0]), list(self._kept[1])
        self._emitted = None

    def moved(self, pose: NDArray[np.float64]) -> bool:
        """Whether `pose` differs from the last correction handed out by the minimum change."""
        last = self._emitted
        return last is None or not (
            np.linalg.norm(pose[:3, 3] - last[:3, 3]) <= self.min_change_m
            and rotation_angle_rad(last, pose) <= self.min_change_rad)

    def take(self, stamp_s: float) -> dict[str, Any]:
        """SourceFrame fields for a frame at `stamp_s` (empty when nothing is due)."""
        out: dict[str, Any] = {}
        due = bisect.bisect_right(self._corrections, stamp_s, key=lambda entry: entry[0])
        if due:
            stamp, pose = self._corrections[due - 1]
            del self._corrections[:due]
            if self.moved(pose):
                self._emitted = pose
                out.update(map_T_odom=pose, applies_from_s=stamp, correction_stamp_s=stamp)
        due = bisect.bisect_right(self._trajectories, stamp_s, key=lambda entry: entry[0])
        if due:  # a newer path supersedes the older ones
            stamp, trajectory = self._trajectories[due - 1]
            del self._trajectories[:due]
            out.update(trajectory=trajectory, trajectory_stamp_s=stamp)
        return out


def rotation_angle_rad(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    cosine = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
    return math.acos(max(-1.0, min(1.0, float(cosine))))


class StampPairer:
    """One-to-one pairing of colour and depth items by stamp, nearest within a slop.

    A colour item is settled once a depth stamp beyond its window has been seen (or at `flush`),
    so every depth that could pair with it has arrived; depth items too old for any later colour
    item are dropped and counted in `unpaired_depth`.
    """

    def __init__(self, slop_s: float, max_pending: int = _MAX_PENDING) -> None:
        self.slop_s = slop_s
        self.max_pending = max_pending
        self.unpaired_depth = 0
        self._rgb: list[tuple[float, int, Any]] = []
        self._depth: list[tuple[float, int, Any]] = []
        self._latest_depth_s = -np.inf
        self._order = itertools.count()

    def add_rgb(self, stamp_s: float, item: Any) -> list[tuple[float, Any, Any | None]]:
        bisect.insort(self._rgb, (stamp_s, next(self._order), item))
        return self._settle(final=False)

    def add_depth(self, stamp_s: float, item: Any) -> list[tuple[float, Any, Any | None]]:
        bisect.insort(self._depth, (stamp_s, next(self._order), item))
        self._latest_depth_s = max(self._latest_depth_s, stamp_s)
        return self._settle(final=False)

    def flush(self) -> list[tuple[float, Any, Any | None]]:
        settled = self._settle(final=True)
        self.unpaired_depth += len(self._depth)
        self._depth.clear()
        return settled

    def _settle(self, final: bool) -> list[tuple[float, Any, Any | None]]:
        """(colour stamp, colour item, depth item or None) for every settled colour item."""
        out = []
        while self._rgb:
            stamp, _, item = self._rgb[0]
            waiting = self._latest_depth_s <= stamp + self.slop_s
            if waiting and not final and len(self._rgb) <= self.max_pending:
                break
            self._rgb.pop(0)
            best: tuple[float, int] | None = None
            for index, (depth_stamp, _, _) in enumerate(self._depth):
                gap = abs(depth_stamp - stamp)
                if gap <= self.slop_s and (best is None or gap < best[0]):
                    best = (gap, index)
            partner = None if best is None else self._depth.pop(best[1])[2]
            out.append((stamp, item, partner))
            while self._depth and self._depth[0][0] < stamp - self.slop_s:
                self._depth.pop(0)
                self.unpaired_depth += 1
        while len(self._depth) > self.max_pending:
            self._depth.pop(0)
            self.unpaired_depth += 1
        return out


def _namespace(topic: str) -> str:
    return topic.removesuffix("/compressed").rsplit("/", 1)[0]


@register_source("rosbag")
class RosbagSource(FrameSource):
    """Frames of a ROS 2 bag directory (or ROS 1 .bag file)."""

    config_type = RosbagSourceConfig

    def __init__(self, target: str, config: RosbagSourceConfig) -> None:
        self.path = Path(target)
        self.config = config
        try:
            typestore = get_typestore(Stores(config.typestore))
        except ValueError:
            raise SourceError(f"unknown typestore {config.typestore!r} "
                              f"(e.g. ros2_jazzy, ros2_humble)") from None
        try:
            self._reader = AnyReader([self.path], default_typestore=typestore)
            self._reader.open()
        except (AnyReaderError, FileNotFoundError, OSError) as exc:
            raise SourceError(f"cannot open bag {self.path}: {exc}") from exc
        self._stats: collections.Counter[str] = collections.Counter()
        try:
            self._resolve_topics()
            self._tf = TfTree()
            self._camera_infos: list[tuple[float, Intrinsics]] = []
            self._odom_header_frame: str | None = None
            self._odom_child_frame: str | None = None
            self._map_T_odom: list[tuple[float, str, tuple[float, ...], tuple[float, ...]]] = []
            self._feed = CorrectionFeed(config.correction_min_change_m,
                                        config.correction_min_change_rad)
            self._read_poses_and_camera_info()
        except BaseException:
            self._reader.close()
            raise
        self._read_stats = dict(self._stats)
        self._pairer = StampPairer(config.pair_slop_s)
        logger.info("rosbag source %s: colour %s, depth %s, camera info %s, pose from %s",
                    self.path, self.rgb_topic, self.depth_topic, self.camera_info_topic,
                    self.odom_topic or self.config.tf_topic)

    # -- topics

    def _resolve_topics(self) -> None:
        topics = {name: info.msgtype for name, info in self._reader.topics.items()}
        config = self.config
        self.rgb_topic = self._pick(
            "colour", config.rgb_topic, topics, (IMAGE, COMPRESSED_IMAGE), _RGB_DEFAULTS,
            lambda name: "depth" not in name.lower())
        self.depth_topic = self._pick(
            "depth", config.depth_topic, topics, (IMAGE,), _DEPTH_DEFAULTS,
            lambda name: "depth" in name.lower())
        if self.rgb_topic is None or self.depth_topic is None:
            raise SourceError(f"bag {self.path}: no colour or depth topic found; set rgb_topic "
                              f"and depth_topic (topics: {sorted(topics)})")
        if self.rgb_topic == self.depth_topic:
            raise SourceError("rgb_topic and depth_topic must differ")
        self.camera_info_topic = None
        if config.fx is None:
            preferred = (f"{_namespace(self.rgb_topic)}/camera_info",)
            self.camera_info_topic = self._pick("camera info", config.camera_info_topic, topics,
                                                (CAMERA_INFO,), preferred, lambda _: True)
            if self.camera_info_topic is None:
                raise SourceError(f"bag {self.path}: no CameraInfo topic; set camera_info_topic "
                                  f"or fx, fy, cx, cy")
        self.odom_topic = None
        if config.pose_source in ("auto", "odom"):
            self.odom_topic = self._pick("odometry", config.odom_topic, topics, (ODOMETRY,),
                                         _ODOM_DEFAULTS, lambda _: True)
            if self.odom_topic is None and config.pose_source == "odom":
                raise SourceError(f"bag {self.path}: no Odometry topic; set odom_topic")
        if self.odom_topic is None and topics.get(config.tf_topic) != TF_MESSAGE:
            raise SourceError(f"bag {self.path}: no pose source (no Odometry topic, "
                              f"no {config.tf_topic})")
        self.path_topic = config.path_topic
        if self.path_topic is not None and topics.get(self.path_topic) != PATH:
            raise SourceError(f"path topic {self.path_topic!r} is not in the bag as {PATH}")
        self._topics = topics

    def _pick(self, what: str, option: str | None, topics: dict[str, str | None],
              types: tuple[str, ...], defaults: tuple[str, ...],
              name_ok: Callable[[str], bool]) -> str | None:
        if option is not None:
            if topics.get(option) not in types:
                raise SourceError(f"{what} topic {option!r} is not in the bag as one of {types}")
            return option
        for name in defaults:
            if topics.get(name) in types:
                return name
        candidates = sorted(n for n, t in topics.items() if t in types and name_ok(n))
        if len(candidates) > 1:
            raise SourceError(f"several {what} topics {candidates}: choose one with an option")
        return candidates[0] if candidates else None

    def _connections(self, *topics: str | None) -> list[Any]:
        wanted = {t for t in topics if t is not None}
        return [c for c in self._reader.connections if c.topic in wanted]

    # -- pass 1: poses and camera info (small messages)

    def _read_poses_and_camera_info(self) -> None:
        config = self.config
        use_tf = self.odom_topic is None
        topics = [self.camera_info_topic, self.odom_topic, config.tf_static_topic,
                  config.tf_topic if config.tf_topic in self._topics else None]
        paths: list[Any] = []
        for connection, _, raw in self._reader.messages(
                connections=self._connections(*topics, self.path_topic)):
            try:
                msg: Any = self._reader.deserialize(raw, connection.msgtype)
            except AnyReaderError as exc:
                logger.warning("undecodable message on %s: %s", connection.topic, exc)
                continue
            if connection.topic == self.path_topic:
                paths.append(msg)
            elif connection.topic == self.camera_info_topic:
                self._add_camera_info(msg)
            elif connection.topic == self.odom_topic:
                parent, child = _frame_id(msg.header.frame_id), _frame_id(msg.child_frame_id)
                self._odom_header_frame = self._odom_header_frame or parent
                self._odom_child_frame = self._odom_child_frame or child
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                self._add_stamped(parent, child, stamp_of(msg.header),
                                  (p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
            elif connection.topic == config.tf_static_topic:
                for transform in msg.transforms:
                    try:
                        matrix = _transform_matrix(transform.transform)
                    except GeometryError as exc:
                        logger.warning("bad static transform: %s", exc)
                        continue
                    self._tf.add_static(_frame_id(transform.header.frame_id),
                                        _frame_id(transform.child_frame_id), matrix)
            else:
                for transform in msg.transforms:
                    t, q = transform.transform.translation, transform.transform.rotation
                    parent = _frame_id(transform.header.frame_id)
                    child = _frame_id(transform.child_frame_id)
                    stamp = stamp_of(transform.header)
                    if parent == config.map_frame:
                        self._map_T_odom.append((stamp, child, (t.x, t.y, t.z),
                                                 (q.x, q.y, q.z, q.w)))
                    elif use_tf:
                        self._add_stamped(parent, child, stamp, (t.x, t.y, t.z),
                                          (q.x, q.y, q.z, q.w))
        odom, base = self._odom_and_base_frames()
        for stamp, child, translation, quat in self._map_T_odom:
            if child == odom:
                try:
                    self._feed.add_correction(stamp, pose_matrix(translation, quat))
                except GeometryError:
                    self._stats["bad_correction"] += 1
        path_frame = config.path_frame or base
        gap, interpolate = config.max_pose_gap_s, config.interpolate_pose
        for msg in paths:
            trajectory, skipped = path_trajectory(
                msg, lambda t: self._tf.lookup(odom, path_frame, t, gap, interpolate))
            self._stats["path_poses_without_odometry"] += skipped
            self._feed.add_trajectory(stamp_of(msg.header), trajectory)
        self._feed.keep()
        self._camera_infos.sort(key=lambda entry: entry[0])
        self._camera_info_stamps = [stamp for stamp, _ in self._camera_infos]
        if self.camera_info_topic is not None and not self._camera_infos:
            raise SourceError(f"{self.camera_info_topic} holds no usable CameraInfo")
        if not self._tf.has_stamped():
            raise SourceError(f"bag {self.path}: no odometry or dynamic transform samples")

    def _add_stamped(self, parent: str, child: str, stamp_s: float,
                     translation: tuple[float, ...], quat: tuple[float, ...]) -> None:
        try:
            self._tf.add_stamped(parent, child, stamp_s, pose_matrix(translation, quat))
        except GeometryError as exc:
            logger.warning("bad pose %s -> %s at %.3f: %s", parent, child, stamp_s, exc)

    def _add_camera_info(self, msg: Any) -> None:
        try:
            intrinsics = camera_info_intrinsics(msg)
        except (GeometryError, IndexError) as exc:
            logger.warning("unusable CameraInfo at %.3f: %s", stamp_of(msg.header), exc)
            return
        self._camera_infos.append((stamp_of(msg.header), intrinsics))

    # -- pass 2: images

    def _odom_and_base_frames(self) -> tuple[str, str]:
        odom = self.config.odom_frame or self._odom_header_frame or "odom"
        base = self.config.base_frame or self._odom_child_frame or "base_link"
        return odom, base

    def _camera_pose(self, stamp_s: float, camera_frame: str) -> NDArray[np.float64] | None:
        odom, base = self._odom_and_base_frames()
        gap, interpolate = self.config.max_pose_gap_s, self.config.interpolate_pose
        pose = self._tf.lookup(odom, camera_frame, stamp_s, gap, interpolate)
        if pose is None and self.config.base_T_camera is not None:
            odom_T_base = self._tf.lookup(odom, base, stamp_s, gap, interpolate)
            if odom_T_base is not None:
                pose = odom_T_base @ np.asarray(self.config.base_T_camera, np.float64).reshape(4, 4)
        return pose

    def _intrinsics_at(self, stamp_s: float, width: int, height: int) -> Intrinsics | None:
        config = self.config
        if config.fx is not None:
            return Intrinsics(fx=config.fx, fy=config.fy, cx=config.cx, cy=config.cy,
                              width=width, height=height, distortion=tuple(config.distortion))
        if not self._camera_infos:
            return None
        index = max(0, bisect.bisect_right(self._camera_info_stamps, stamp_s) - 1)
        return self._camera_infos[index][1]

    def _assemble(self, stamp_s: float, rgb_msg: Any, depth_msg: Any | None) -> SourceFrame | None:
        if depth_msg is None:
            self._stats["no_depth"] += 1
            return None
        camera_frame = self.config.camera_frame or _frame_id(rgb_msg.header.frame_id)
        pose = self._camera_pose(stamp_s, camera_frame)
        if pose is None:
            self._stats["no_pose"] += 1
            return None
        try:
            rgb = (compressed_to_rgb(rgb_msg) if self._topics[self.rgb_topic] == COMPRESSED_IMAGE
                   else image_to_rgb(rgb_msg))
            depth_m, native_units = image_to_depth_m(depth_msg)
        except SourceError as exc:
            logger.debug("bad image at %.3f: %s", stamp_s, exc)
            self._stats["bad_image"] += 1
            return None
        height, width = rgb.shape[:2]
        intrinsics = self._intrinsics_at(stamp_s, width, height)
        if intrinsics is None:
            self._stats["no_camera_info"] += 1
            return None
        if depth_m.shape != (height, width) or (intrinsics.width, intrinsics.height) != (
                width, height):
            self._stats["size_mismatch"] += 1
            return None
        corrections = self._feed.take(stamp_s)
        self._stats["corrections"] += "map_T_odom" in corrections
        self._stats["trajectories"] += "trajectory" in corrections
        frame = SourceFrame(
            seq=self._stats["frames"], stamp_s=stamp_s, rgb=rgb, depth_m=depth_m,
            intrinsics=intrinsics, odom_T_camera=pose,
            depth_units_per_m=native_units or self.config.float_depth_units_per_m,
            **corrections)
        self._stats["frames"] += 1
        return frame

    def __iter__(self) -> Iterator[SourceFrame]:
        self._stats = collections.Counter(frames=0, **self._read_stats)
        self._pairer = StampPairer(self.config.pair_slop_s)
        self._feed.rewind()
        connections = self._connections(self.rgb_topic, self.depth_topic)
        for connection, _, raw in self._reader.messages(connections=connections):
            try:
                msg: Any = self._reader.deserialize(raw, connection.msgtype)
            except AnyReaderError as exc:
                logger.warning("undecodable message on %s: %s", connection.topic, exc)
                self._stats["bad_message"] += 1
                continue
            if connection.topic == self.rgb_topic:
                self._stats["rgb_frames"] += 1
                settled = self._pairer.add_rgb(stamp_of(msg.header), msg)
            else:
                settled = self._pairer.add_depth(stamp_of(msg.header), msg)
            for stamp, rgb_msg, depth_msg in settled:
                frame = self._assemble(stamp, rgb_msg, depth_msg)
                if frame is not None:
                    yield frame
        for stamp, rgb_msg, depth_msg in self._pairer.flush():
            frame = self._assemble(stamp, rgb_msg, depth_msg)
            if frame is not None:
                yield frame

    def stats(self) -> dict[str, int]:
        """rgb_frames, frames (yielded), and no_depth, no_pose, no_camera_info, bad_image,
        bad_message, size_mismatch, unpaired_depth; corrections and trajectories (sent with
        frames), bad_correction, path_poses_without_odometry."""
        out = {key: 0 for key in ("rgb_frames", "frames", "no_depth", "no_pose",
                                  "no_camera_info", "bad_image", "bad_message", "size_mismatch",
                                  "corrections", "trajectories", "bad_correction",
                                  "path_poses_without_odometry")}
        out.update(self._stats)
        out["unpaired_depth"] = self._pairer.unpaired_depth
        return out

    def close(self) -> None:
        self._reader.close()
