"""`ros2:ENDPOINT`: live RGB-D frames from a ROS 2 rover over Zenoh, read without a ROS install.

The source opens its own Zenoh client session to the rover's router (rmw_zenoh's `rmw_zenohd`,
tcp port 7447, or a zenoh-bridge-ros2dds), separate from the session the bridge publishes on,
and subscribes to the colour, depth, CameraInfo and pose topics the way a ROS 2 subscription
does (keys, attachments, type hashes and liveliness tokens of each release: see
`crossmaps.services.bridge.ros2.keys`). `ENDPOINT` is the router, e.g. `ros2:tcp/rover:7447`;
`ros2:-` takes the `connect` option (default tcp/127.0.0.1:7447).

Colour is `sensor_msgs/msg/Image` (rgb8, bgr8, rgba8, bgra8, mono8) or `CompressedImage` (the
type follows the image_transport name: a topic ending in `/compressed` is compressed), depth an
Image in 16UC1 (millimetres) or 32FC1 (metres) registered to the colour camera. Messages decode
with rosbags and the rosbag source's converters.

Poses: the camera optical frame in odom at the colour stamp, odom <- base from /tf
(`pose_source="tf"`) or an Odometry topic (`"odom"`), composed with base <- camera from
/tf_static (received from the publishers' caches, as transient-local subscriptions are). A frame
waits up to `pose_wait_s` for a pose sample at or after its stamp, and for the CameraInfo and
static transforms (a new subscriber fetches those from the publishers' caches, and its first live
samples may come first); then it is interpolated (slerp)
between the samples either side within `max_pose_gap_s`, or takes the nearest within it, or is
counted in `no_pose`. The map <- odom transform SLAM publishes on /tf rides on the first frame
at or after its stamp as `SourceFrame.map_T_odom`, a correction valid from that stamp on,
whenever it has moved by more than the configured change; an optional `path_topic`
(`nav_msgs/msg/Path` of corrected keyframes: RTAB-Map's mapPath, any optimiser's) rides likewise
as a trajectory correction, each keyframe's map <- base times the inverse of the odometry at its
stamp, looked up in a trail of the rover's odometry (`odometry_trail_s` of it, a sample every
`odometry_trail_step_s`).

Colour and depth pair one-to-one by header stamp within `pair_slop_s`; everything that cannot be
used (no partner, no pose, no CameraInfo, bad CDR, another message definition, a sample without
rmw_zenoh's attachment, queue overflow) is counted in `stats()`, never guessed. A live source is
endless: `duration_s`, `max_frames` and `idle_timeout_s` end it, and `close()` (from any thread)
ends the iteration.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh
import zenoh.ext
from numpy.typing import NDArray

from crossmaps.services.bridge.sources.base import (
    FrameSource,
    SourceError,
    SourceFrame,
    check_gap_s,
    register_source,
)
from crossmaps.shared.geometry import (
    GeometryError,
    Intrinsics,
    pose_matrix,
    validate_pose,
)
from crossmaps.shared.transport import DEFAULT_ROUTER_ENDPOINT, ZenohFlags, open_session

try:
    from rosbags.serde import SerdeError

    from crossmaps.services.bridge.ros2 import keys
    from crossmaps.services.bridge.sources.rosbag import (
        CAMERA_INFO,
        COMPRESSED_IMAGE,
        IMAGE,
        ODOMETRY,
        PATH,
        TF_MESSAGE,
        CorrectionFeed,
        StampPairer,
        TfTree,
        camera_info_intrinsics,
        compressed_to_rgb,
        image_to_depth_m,
        image_to_rgb,
        path_trajectory,
        stamp_of,
    )
except ImportError as exc:  # the rover installs the bridge extra for ROS 2
    raise SourceError("the ros2 source needs rosbags: pip install 'crossmaps[bridge]'") from exc

logger = logging.getLogger(__name__)

_RGB_TYPES = {"image": IMAGE, "compressed": COMPRESSED_IMAGE}
_SMALL_QUEUE_MESSAGES = 4096
_WAIT_SLICE_S = 0.05
_STAT_KEYS = (
    "rgb_frames", "depth_frames", "frames", "no_depth", "unpaired_depth", "no_pose",
    "no_camera_info", "bad_image", "bad_cdr", "size_mismatch", "type_hash_mismatch",
    "no_attachment", "bad_attachment", "lost_samples", "duplicates", "dropped_queue_full",
    "bad_transform", "corrections", "trajectories", "path_poses_without_odometry",
    "unexpected_type", "other_keys",
)


@dataclass(frozen=True)
class Ros2SourceConfig:
    """Options of `ros2:ENDPOINT` (topic names are ROS names: relative ones resolve in
    `namespace`)."""

    connect: tuple[str, ...] = ()
    """Router endpoints when the target is "-" (default tcp/127.0.0.1:7447); a comma-separated
    string is accepted."""
    domain_id: int = 0
    flavour: str = "rmw_zenoh"
    """"rmw_zenoh" (the rover runs rmw_zenoh_cpp) or "ros2dds" (a zenoh-bridge-ros2dds)."""
    release: str = "auto"
    """humble, jazzy, kilted, lyrical, rolling, or auto (any known type hash is accepted)."""
    namespace: str = ""
    """rmw_zenoh: the namespace relative topic names resolve in. ros2dds: the bridge's
    `namespace`, which prefixes every key (/tf and /tf_static too)."""
    rgb_topic: str = "camera/color/image_raw"
    rgb_type: str = "auto"
    """"image", "compressed", or "auto" (compressed when the topic ends in /compressed)."""
    depth_topic: str = "camera/aligned_depth_to_color/image_raw"
    camera_info_topic: str | None = None
    """Default: camera_info beside the colour topic."""
    pose_source: str = "tf"
    """"tf" (odom <- base from /tf) or "odom" (from an Odometry topic)."""
    odom_topic: str = "odom"
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    odom_frame: str | None = None
    """Default: the Odometry header's frame_id ("odom" mode), else "odom"."""
    base_frame: str | None = None
    """Default: the Odometry child_frame_id ("odom" mode), else "base_link"."""
    camera_frame: str | None = None
    """Camera optical frame. Default: the colour image's header frame_id."""
    map_frame: str = "map"
    """map <- odom on /tf becomes the frames' map_T_odom correction."""
    base_T_camera: tuple[float, ...] | None = None
    """16 floats, row-major: base <- camera optical, used where /tf_static lacks the camera."""
    pair_slop_s: float = 0.02
    max_pose_gap_s: float = 0.1
    interpolate_pose: bool = True
    pose_wait_s: float = 0.2
    """Longest wall time a paired frame waits for a pose sample at or after its stamp (and for
    its CameraInfo and static transforms)."""
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    distortion: tuple[float, ...] = ()
    """With fx..cy, which replace CameraInfo."""
    float_depth_units_per_m: float = 1000.0
    """Wire depth scale for 32FC1 depth (16UC1 keeps its millimetres)."""
    duration_s: float | None = None
    """Stop after this long (wall time); None runs until closed."""
    max_frames: int | None = None
    idle_timeout_s: float | None = None
    """Stop when no image has arrived for this long (after the first one)."""
    queue_images: int = 8
    """Received images per stream waiting to be decoded (colour and depth share a queue of twice
    this); beyond it the oldest are dropped, so a slow consumer gets the newest frames."""
    max_pending_frames: int = 16
    """Colour images waiting for their depth partner."""
    tf_buffer_samples: int = 256
    """Stamped samples kept per transform link."""
    correction_min_change_m: float = 0.005
    correction_min_change_rad: float = 0.002
    path_topic: str | None = None
    """A nav_msgs/msg/Path of corrected keyframes (the map frame <- `path_frame`): trajectory
    corrections."""
    path_frame: str | None = None
    """The frame the path's poses place. Default: the base frame."""
    odometry_trail_s: float = 3600.0
    """How much of the rover's odometry is kept to convert a path's keyframes."""
    odometry_trail_step_s: float = 0.1
    connect_timeout_s: float | None = None
    """How long to wait for the router when opening; None waits (any start order works)."""
    shared_memory: bool = True

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # normalise values that arrive from the command line
        if isinstance(self.connect, str):
            set_(self, "connect", tuple(e.strip() for e in self.connect.split(",") if e.strip()))
        else:
            set_(self, "connect", tuple(str(e) for e in self.connect))
        set_(self, "distortion", tuple(float(v) for v in self.distortion))
        if self.base_T_camera is not None:
            set_(self, "base_T_camera", tuple(float(v) for v in self.base_T_camera))
            try:
                validate_pose(np.asarray(self.base_T_camera, np.float64).reshape(4, 4))
            except (GeometryError, ValueError) as exc:
                raise SourceError(f"base_T_camera must be a rigid 4x4, row-major: {exc}") from exc
        if not isinstance(self.domain_id, int) or not 0 <= self.domain_id <= 232:
            raise SourceError("domain_id must be an integer 0..232")
        if self.flavour not in keys.FLAVOURS:
            raise SourceError(f"flavour must be one of {keys.FLAVOURS}")
        try:
            keys.check_release(self.release)
        except keys.Ros2KeyError as exc:
            raise SourceError(str(exc)) from exc
        if self.rgb_type not in ("auto", *_RGB_TYPES):
            raise SourceError("rgb_type must be 'auto', 'image' or 'compressed'")
        if self.pose_source not in ("tf", "odom"):
            raise SourceError("pose_source must be 'tf' or 'odom'")
        for name in ("pair_slop_s", "max_pose_gap_s", "pose_wait_s"):
            check_gap_s(getattr(self, name), name)
        for name in ("duration_s", "idle_timeout_s", "connect_timeout_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise SourceError(f"{name} must be a positive number of seconds")
        for name, low in (("max_frames", 1), ("queue_images", 1), ("max_pending_frames", 1),
                          ("tf_buffer_samples", 2)):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int) and value >= low):
                raise SourceError(f"{name} must be an integer >= {low}")
        given = [v is not None for v in (self.fx, self.fy, self.cx, self.cy)]
        if any(given) and not all(given):
            raise SourceError("ros2 source: give all of fx, fy, cx, cy or none of them")
        if not self.float_depth_units_per_m > 0:
            raise SourceError("float_depth_units_per_m must be positive")
        if not (self.correction_min_change_m >= 0 and self.correction_min_change_rad >= 0):
            raise SourceError("correction_min_change_m and _rad must be >= 0")
        if not (self.odometry_trail_s > 0 and self.odometry_trail_step_s > 0):
            raise SourceError("odometry_trail_s and odometry_trail_step_s must be > 0")


class OdometryTrail:
    """A long, thinned record of odom <- base (one sample per `step_s`, the newest `span_s`):
    what a path's old keyframes are converted with, long after /tf's buffer let them go."""

    def __init__(self, span_s: float, step_s: float) -> None:
        self.step_s = step_s
        self._max = max(2, math.ceil(span_s / step_s))
        self._tree = TfTree(max_samples_per_link=self._max)
        self._last = -math.inf

    def add(self, parent: str, child: str, stamp_s: float, pose: NDArray[np.float64]) -> None:
        if stamp_s >= self._last + self.step_s or stamp_s < self._last:
            self._tree.add_stamped(parent, child, stamp_s, pose)
            self._last = stamp_s

    def lookup(self, odom: str, frame: str, stamp_s: float) -> NDArray[np.float64] | None:
        return self._tree.lookup(odom, frame, stamp_s, 2.0 * self.step_s)


@dataclass(frozen=True)
class _Stream:
    """One subscribed topic: its role, ROS name, type, and the hashes we decode."""

    role: str
    """rgb, depth, camera_info, odom, tf, tf_static."""
    topic: str
    msgtype: str
    hashes: frozenset[str]


def _endpoints(target: str, connect: tuple[str, ...]) -> tuple[str, ...]:
    from_target = tuple(e.strip() for e in target.split(",") if e.strip() and e.strip() != "-")
    if from_target and connect and from_target != connect:
        raise SourceError(f"ros2 source: endpoint given twice ({target!r} and connect={connect})")
    return from_target or connect or (DEFAULT_ROUTER_ENDPOINT,)


def open_ros_session(endpoints: Sequence[str], shared_memory: bool = True,
                     connect_timeout_s: float | None = None) -> zenoh.Session:
    """A Zenoh client session to the rover's router (ours: multicast off, fast reconnects)."""
    extra = {}
    if connect_timeout_s is not None:
        extra["connect/timeout_ms"] = str(max(1, round(connect_timeout_s * 1e3)))
    flags = ZenohFlags(connect=tuple(endpoints), mode="client", shared_memory=shared_memory,
                       extra=extra)
    try:
        return open_session(flags)
    except zenoh.ZError as exc:
        raise SourceError(f"cannot reach the ROS 2 router at {', '.join(endpoints)}: "
                          f"{exc}") from exc


@register_source("ros2")
class Ros2Source(FrameSource):
    """Frames of a live ROS 2 rover, over its Zenoh router."""

    config_type = Ros2SourceConfig

    def __init__(self, target: str, config: Ros2SourceConfig) -> None:
        self.config = config
        self.endpoints = _endpoints(target, config.connect)
        self._typestore = keys.typestore_for(config.release)
        self.streams = self._resolve_streams()
        self._rgb_compressed = self.streams[0].msgtype == COMPRESSED_IMAGE
        self._lock = threading.Condition()
        self._stats: collections.Counter[str] = collections.Counter()
        self._images: collections.deque[tuple[_Stream, bytes]] = collections.deque()
        self._small: collections.deque[tuple[_Stream, bytes]] = collections.deque(
            maxlen=_SMALL_QUEUE_MESSAGES)
        self._last_seq: dict[bytes, int] = {}
        self._warned: set[str] = set()
        self._last_image_wall: float | None = None
        self._closed = threading.Event()
        self._tf = TfTree(max_samples_per_link=config.tf_buffer_samples)
        self._latest_pose_stamp_s = -math.inf
        self._intrinsics: Intrinsics | None = None
        self._odom_header_frame: str | None = None
        self._odom_child_frame: str | None = None
        self._feed = CorrectionFeed(config.correction_min_change_m,
                                    config.correction_min_change_rad)
        self._trail = OdometryTrail(config.odometry_trail_s, config.odometry_trail_step_s)
        self._pairer = StampPairer(config.pair_slop_s, config.max_pending_frames)
        self._waiting: collections.deque[tuple[float, Any, Any | None, float]] = (
            collections.deque())
        self._handles: list[Any] = []
        self._session = open_ros_session(self.endpoints, config.shared_memory,
                                         config.connect_timeout_s)
        try:
            self._declare()
        except BaseException:
            self.close()
            raise
        logger.info("ros2 source %s (%s, release %s, domain %d): %s", ",".join(self.endpoints),
                    config.flavour, config.release, config.domain_id,
                    ", ".join(f"{s.role} {s.topic} [{s.msgtype}]" for s in self.streams))

    # -- topics and subscriptions

    def _resolve_streams(self) -> list[_Stream]:
        config = self.config

        def resolve(name: str) -> str:
            try:
                # ros2dds puts its namespace in front of every key, so names stay as given
                return keys.resolve_topic(
                    name, config.namespace if config.flavour == "rmw_zenoh" else "")
            except keys.Ros2KeyError as exc:
                raise SourceError(str(exc)) from exc

        rgb_topic = resolve(config.rgb_topic)
        rgb_type = _RGB_TYPES.get(config.rgb_type) or (
            COMPRESSED_IMAGE if rgb_topic.endswith("/compressed") else IMAGE)
        info_topic = resolve(config.camera_info_topic or
                             rgb_topic.removesuffix("/compressed").rsplit("/", 1)[0]
                             + "/camera_info")
        wanted = [("rgb", rgb_topic, rgb_type), ("depth", resolve(config.depth_topic), IMAGE),
                  ("camera_info", info_topic, CAMERA_INFO),
                  ("tf", resolve(config.tf_topic), TF_MESSAGE),
                  ("tf_static", resolve(config.tf_static_topic), TF_MESSAGE)]
        if config.pose_source == "odom":
            wanted.append(("odom", resolve(config.odom_topic), ODOMETRY))
        if config.path_topic is not None:
            wanted.append(("path", resolve(config.path_topic), PATH))
        if config.fx is not None:
            wanted = [w for w in wanted if w[0] != "camera_info"]
        names = [topic for _, topic, _ in wanted]
        if len(set(names)) != len(names):
            raise SourceError(f"ros2 source: two roles share a topic: {names}")
        return [_Stream(role, topic, msgtype, keys.accepted_type_hashes(config.release, msgtype))
                for role, topic, msgtype in wanted]

    def _key_of(self, stream: _Stream) -> str:
        if self.config.flavour == "ros2dds":
            return keys.ros2dds_key(self.config.namespace, stream.topic)
        return keys.rmw_zenoh_subscription_key(self.config.domain_id, stream.topic,
                                               stream.msgtype)

    def _declare(self) -> None:
        config, session = self.config, self._session
        for stream in self.streams:
            callback = self._callback(stream)
            if stream.role in ("camera_info", "tf_static"):  # transient local: read the caches
                handle = zenoh.ext.declare_advanced_subscriber(
                    session, self._key_of(stream), callback,
                    history=zenoh.ext.HistoryConfig(detect_late_publishers=True))
            else:
                handle = session.declare_subscriber(self._key_of(stream), callback)
            self._handles.append(handle)
        if config.flavour == "rmw_zenoh":
            self._declare_tokens()
            discovery = f"{keys.ADMIN_SPACE}/{config.domain_id}/**"
        else:
            discovery = f"@/*/{keys.ADMIN_SPACE}/**"
        self._handles.append(session.liveliness().declare_subscriber(
            discovery, self._on_token, history=True))

    def _declare_tokens(self) -> None:
        """Our node and subscriptions, as rmw_zenoh declares them: they show in `ros2 node
        list` and `ros2 topic info`, and Lyrical/Rolling image publishers send only once they see
        a subscription (on `_buf_cpu`, for the CPU buffer backend we name)."""
        config, zid = self.config, str(self._session.zid())
        namespace = "/" + config.namespace.strip("/")
        node = {"domain_id": config.domain_id, "zid": zid, "node_id": "0", "enclave": "/",
                "namespace": namespace, "node": "crossmaps_bridge"}
        tokens = [keys.LivelinessEntity(entity_id="0", kind="NN", **node)]
        release = "jazzy" if config.release == "auto" else config.release
        for index, stream in enumerate(self.streams, start=1):
            qos = {"tf_static": keys.TRANSIENT_LOCAL_QOS, "rgb": keys.SENSOR_DATA_QOS,
                   "depth": keys.SENSOR_DATA_QOS}.get(stream.role, keys.DEFAULT_QOS)
            tokens.append(keys.LivelinessEntity(
                entity_id=str(index), kind="MS", topic=stream.topic, msgtype=stream.msgtype,
                type_hash=keys.type_hash(release, stream.msgtype), qos=qos,
                extra=(keys.CPU_BACKENDS,), **node))
        for token in tokens:
            self._handles.append(self._session.liveliness().declare_token(token.key()))

    def _callback(self, stream: _Stream) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            payload = self._accept(stream, sample)
            if payload is None:
                return
            with self._lock:
                if stream.role in ("rgb", "depth"):
                    if len(self._images) >= 2 * self.config.queue_images:
                        self._images.popleft()
                        self._stats["dropped_queue_full"] += 1
                    self._images.append((stream, payload))
                    self._last_image_wall = time.monotonic()
                else:
                    if len(self._small) == self._small.maxlen:
                        self._stats["dropped_queue_full"] += 1
                    self._small.append((stream, payload))
                self._lock.notify_all()

        return on_sample

    def _count(self, key: str, n: int = 1) -> None:
        with self._lock:
            self._stats[key] += n

    def _warn_once(self, key: str, message: str, *args: object) -> None:
        if key not in self._warned:
            self._warned.add(key)
            logger.warning(message, *args)

    def _accept(self, stream: _Stream, sample: zenoh.Sample) -> bytes | None:
        """The sample's CDR if it is this stream's data in the definition we decode; counts and
        drops the rest (on Zenoh's thread: only cheap checks here)."""
        if self.config.flavour == "ros2dds":
            return sample.payload.to_bytes()
        key = str(sample.key_expr)
        hash_ = keys.parse_rmw_zenoh_key(key, self.config.domain_id, stream.topic,
                                         stream.msgtype)
        if hash_ is None:
            self._count("other_keys")
            return None
        if hash_ not in stream.hashes:
            self._count("type_hash_mismatch")
            self._warn_once(key, "%s: published with another message definition of %s (type "
                            "hash %s); not decoding it", stream.topic, stream.msgtype, hash_)
            return None
        if sample.attachment is None:  # rmw_zenoh subscriptions drop these too
            self._count("no_attachment")
            return None
        try:
            attachment = keys.parse_attachment(sample.attachment.to_bytes())
        except keys.Ros2KeyError:
            self._count("bad_attachment")
            return None
        with self._lock:
            last = self._last_seq.get(attachment.source_gid)
            seq = attachment.sequence_number
            if last is not None and seq <= last:  # the same sample on another buffer key
                self._stats["duplicates"] += 1
                return None
            if last is not None and seq > last + 1:
                self._stats["lost_samples"] += seq - last - 1
            self._last_seq[attachment.source_gid] = seq
        return sample.payload.to_bytes()

    def _on_token(self, sample: zenoh.Sample) -> None:
        """Warn about publishers of our topics with a type we do not subscribe to."""
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        if self.config.flavour == "rmw_zenoh":
            entity = keys.parse_liveliness_key(key)
            if entity is None or entity.kind != "MP" or entity.domain_id != self.config.domain_id:
                return
            topic, msgtype = entity.topic, entity.msgtype
            streams = [s for s in self.streams if s.topic == topic]
        else:
            parsed = keys.parse_ros2dds_liveliness_key(key)
            if parsed is None or parsed[0] != "MP":
                return
            _, topic, msgtype = parsed
            streams = [s for s in self.streams if "/" + self._key_of(s) == topic]
        for stream in streams:
            if stream.msgtype != msgtype:
                self._count("unexpected_type")
                self._warn_once(f"type:{topic}:{msgtype}", "%s is published as %s, not %s%s",
                                topic, msgtype, stream.msgtype,
                                " (set rgb_type)" if stream.role == "rgb" else "")

    # -- decoding

    def _decode(self, stream: _Stream, payload: bytes) -> Any | None:
        try:
            return self._typestore.deserialize_cdr(payload, stream.msgtype)
        except SerdeError as exc:
            self._count("bad_cdr")
            self._warn_once(f"cdr:{stream.topic}", "%s: undecodable CDR (%s)", stream.topic, exc)
            return None

    def _handle_small(self, stream: _Stream, msg: Any) -> None:
        if stream.role == "camera_info":
            try:
                self._intrinsics = camera_info_intrinsics(msg)
            except (GeometryError, IndexError) as exc:
                self._count("bad_image")
                self._warn_once("camera_info", "unusable CameraInfo: %s", exc)
        elif stream.role == "path":
            self._add_path(msg)
        elif stream.role == "odom":
            parent, child = msg.header.frame_id.lstrip("/"), msg.child_frame_id.lstrip("/")
            self._odom_header_frame = self._odom_header_frame or parent
            self._odom_child_frame = self._odom_child_frame or child
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            self._add_stamped(parent, child, stamp_of(msg.header), (p.x, p.y, p.z),
                              (q.x, q.y, q.z, q.w), pose_sample=True)
        else:
            for transform in msg.transforms:
                parent = transform.header.frame_id.lstrip("/")
                child = transform.child_frame_id.lstrip("/")
                t, q = transform.transform.translation, transform.transform.rotation
                translation, quat = (t.x, t.y, t.z), (q.x, q.y, q.z, q.w)
                if stream.role == "tf_static":
                    try:
                        self._tf.add_static(parent, child, pose_matrix(translation, quat))
                    except GeometryError:
                        self._count("bad_transform")
                    continue
                stamp = stamp_of(transform.header)
                if parent == self.config.map_frame and child == self._odom_frame():
                    self._set_correction(stamp, translation, quat)
                elif not (self.config.pose_source == "odom" and child == self._base_frame()):
                    self._add_stamped(parent, child, stamp, translation, quat,
                                      pose_sample=self.config.pose_source == "tf")

    def _add_stamped(self, parent: str, child: str, stamp_s: float,
                     translation: tuple[float, ...], quat: tuple[float, ...],
                     pose_sample: bool) -> None:
        try:
            pose = pose_matrix(translation, quat)
        except GeometryError:
            self._count("bad_transform")
            return
        self._tf.add_stamped(parent, child, stamp_s, pose)
        if parent == self._odom_frame() and child == self._base_frame():
            self._trail.add(parent, child, stamp_s, pose)
        if pose_sample:
            self._latest_pose_stamp_s = max(self._latest_pose_stamp_s, stamp_s)

    def _set_correction(self, stamp_s: float, translation: tuple[float, ...],
                        quat: tuple[float, ...]) -> None:
        try:
            matrix = pose_matrix(translation, quat)
        except GeometryError:
            self._count("bad_transform")
            return
        self._feed.add_correction(stamp_s, matrix)

    def _add_path(self, msg: Any) -> None:
        """A path of corrected keyframes: map <- odom at their stamps, from the odometry trail
        (base <- path frame from the static transforms, where the path places another)."""
        odom, base = self._odom_frame(), self._base_frame()
        frame = self.config.path_frame or base

        def odom_T_frame(stamp_s: float) -> NDArray[np.float64] | None:
            odom_T_base = self._trail.lookup(odom, base, stamp_s)
            if odom_T_base is None or frame == base:
                return odom_T_base
            base_T_frame = self._tf.lookup(base, frame, stamp_s, 0.0)
            return None if base_T_frame is None else odom_T_base @ base_T_frame

        trajectory, skipped = path_trajectory(msg, odom_T_frame)
        self._count("path_poses_without_odometry", skipped)
        self._feed.add_trajectory(stamp_of(msg.header), trajectory)

    def _odom_frame(self) -> str:
        return self.config.odom_frame or self._odom_header_frame or "odom"

    def _base_frame(self) -> str:
        return self.config.base_frame or self._odom_child_frame or "base_link"

    # -- frames

    def _camera_pose(self, stamp_s: float, camera_frame: str) -> NDArray[np.float64] | None:
        config = self.config
        gap, interpolate = config.max_pose_gap_s, config.interpolate_pose
        pose = self._tf.lookup(self._odom_frame(), camera_frame, stamp_s, gap, interpolate)
        if pose is None and config.base_T_camera is not None:
            odom_T_base = self._tf.lookup(self._odom_frame(), self._base_frame(), stamp_s, gap,
                                          interpolate)
            if odom_T_base is not None:
                pose = odom_T_base @ np.asarray(config.base_T_camera, np.float64).reshape(4, 4)
        return pose

    def _intrinsics_for(self, width: int, height: int) -> Intrinsics | None:
        config = self.config
        if config.fx is not None:
            return Intrinsics(fx=config.fx, fy=config.fy, cx=config.cx, cy=config.cy,
                              width=width, height=height, distortion=config.distortion)
        return self._intrinsics

    def _has_camera(self, stamp_s: float, rgb_msg: Any) -> bool:
        """Whether the frame's intrinsics and camera pose are known (the cached CameraInfo and
        /tf_static reach a new subscriber after its first live samples may have)."""
        if self.config.fx is None and self._intrinsics is None:
            return False
        camera_frame = self.config.camera_frame or rgb_msg.header.frame_id.lstrip("/")
        return self._camera_pose(stamp_s, camera_frame) is not None

    def _assemble(self, stamp_s: float, rgb_msg: Any, depth_msg: Any | None) -> SourceFrame | None:
        if depth_msg is None:
            self._count("no_depth")
            return None
        camera_frame = self.config.camera_frame or rgb_msg.header.frame_id.lstrip("/")
        pose = self._camera_pose(stamp_s, camera_frame)
        if pose is None:
            self._count("no_pose")
            return None
        try:
            rgb = (compressed_to_rgb(rgb_msg) if self._rgb_compressed
                   else image_to_rgb(rgb_msg))
            depth_m, native_units = image_to_depth_m(depth_msg)
        except SourceError as exc:
            self._count("bad_image")
            self._warn_once("image", "unusable image at %.3f: %s", stamp_s, exc)
            return None
        height, width = rgb.shape[:2]
        intrinsics = self._intrinsics_for(width, height)
        if intrinsics is None:
            self._count("no_camera_info")
            return None
        if depth_m.shape != (height, width) or (intrinsics.width, intrinsics.height) != (
                width, height):
            self._count("size_mismatch")
            return None
        corrections = self._feed.take(stamp_s)
        with self._lock:
            seq = self._stats["frames"]
            self._stats["frames"] += 1
            self._stats["corrections"] += "map_T_odom" in corrections
            self._stats["trajectories"] += "trajectory" in corrections
        return SourceFrame(
            seq=seq, stamp_s=stamp_s, rgb=rgb, depth_m=depth_m, intrinsics=intrinsics,
            odom_T_camera=pose,
            depth_units_per_m=native_units or self.config.float_depth_units_per_m,
            **corrections)

    def _take(self, timeout_s: float) -> tuple[list[tuple[_Stream, bytes]],
                                               list[tuple[_Stream, bytes]]]:
        with self._lock:
            if not self._small and not self._images and not self._closed.is_set():
                self._lock.wait(timeout_s)
            small, images = list(self._small), list(self._images)
            self._small.clear()
            self._images.clear()
        return small, images

    def _settle(self, images: list[tuple[_Stream, bytes]]) -> None:
        for stream, payload in images:
            msg = self._decode(stream, payload)
            if msg is None:
                continue
            stamp = stamp_of(msg.header)
            if stream.role == "rgb":
                self._count("rgb_frames")
                settled = self._pairer.add_rgb(stamp, msg)
            else:
                self._count("depth_frames")
                settled = self._pairer.add_depth(stamp, msg)
            now = time.monotonic()
            self._waiting.extend((s, rgb, depth, now) for s, rgb, depth in settled)

    def _ready(self, final: bool) -> Iterator[SourceFrame]:
        """Assemble waiting pairs in order, each once its pose can be interpolated, its wait is
        over, or the stream ends."""
        now = time.monotonic()
        while self._waiting:
            stamp, rgb_msg, depth_msg, settled_at = self._waiting[0]
            if not (final or depth_msg is None or now - settled_at >= self.config.pose_wait_s
                    or (self._latest_pose_stamp_s >= stamp and self._has_camera(stamp, rgb_msg))):
                return
            self._waiting.popleft()
            frame = self._assemble(stamp, rgb_msg, depth_msg)
            if frame is not None:
                yield frame

    def __iter__(self) -> Iterator[SourceFrame]:
        config = self.config
        start = time.monotonic()
        yielded = 0

        def done() -> bool:
            now = time.monotonic()
            last_image = self._last_image_wall
            return (self._closed.is_set()
                    or (config.max_frames is not None and yielded >= config.max_frames)
                    or (config.duration_s is not None and now - start >= config.duration_s)
                    or (config.idle_timeout_s is not None and last_image is not None
                        and now - max(last_image, start) >= config.idle_timeout_s))

        while not done():
            small, images = self._take(_WAIT_SLICE_S)
            for stream, payload in small:
                msg = self._decode(stream, payload)
                if msg is not None:
                    self._handle_small(stream, msg)
            self._settle(images)
            for frame in self._ready(final=False):
                yield frame
                yielded += 1
                if done():
                    break
        if self._closed.is_set() or (config.max_frames is not None
                                     and yielded >= config.max_frames):
            return
        # the stream ended by time: what is still queued and paired goes out, nothing waits
        small, images = self._take(0.0)
        for stream, payload in small:
            msg = self._decode(stream, payload)
            if msg is not None:
                self._handle_small(stream, msg)
        self._settle(images)
        now = time.monotonic()
        self._waiting.extend((s, rgb, depth, now) for s, rgb, depth in self._pairer.flush())
        for frame in self._ready(final=True):
            yield frame
            yielded += 1
            if config.max_frames is not None and yielded >= config.max_frames:
                return

    def stats(self) -> dict[str, int]:
        """rgb_frames, depth_frames and frames (yielded); no_depth, unpaired_depth, no_pose,
        no_camera_info, bad_image, size_mismatch (frames not made); bad_cdr, type_hash_mismatch
        (another message definition), no_attachment, bad_attachment, duplicates, other_keys
        (samples dropped); lost_samples (gaps in the publishers' sequence numbers),
        dropped_queue_full, bad_transform, corrections (map <- odom sent), trajectories (paths
        sent), path_poses_without_odometry, unexpected_type (publishers of our topics with
        another type)."""
        with self._lock:
            out = {key: 0 for key in _STAT_KEYS}
            out.update(self._stats)
            out["unpaired_depth"] = self._pairer.unpaired_depth
        return out

    def close(self) -> None:
        """Undeclare everything and close the session; an iteration in progress ends."""
        with self._lock:
            if self._closed.is_set():
                return
            self._closed.set()
            self._lock.notify_all()
        # outside the lock: undeclaring waits for callbacks in flight, which take it
        for handle in reversed(self._handles):
            try:
                handle.undeclare()
            except zenoh.ZError as exc:  # the session may already be gone
                logger.debug("undeclare: %s", exc)
        self._handles.clear()
        self._session.close()


def list_topics(connect: str | Sequence[str] = DEFAULT_ROUTER_ENDPOINT, domain_id: int = 0,
                flavour: str = "rmw_zenoh", timeout_s: float = 2.0) -> list[tuple[str, str]]:
    """(topic, ROS type) of every publisher and subscription the rover's router knows, sorted:
    from rmw_zenoh's `@ros2_lv/<domain>/**` tokens, or a ros2dds bridge's `@/*/@ros2_lv/**`
    (whose topics carry the bridge namespace)."""
    if flavour not in keys.FLAVOURS:
        raise SourceError(f"flavour must be one of {keys.FLAVOURS}")
    endpoints = (connect,) if isinstance(connect, str) else tuple(connect)
    selector = (f"{keys.ADMIN_SPACE}/{domain_id}/**" if flavour == "rmw_zenoh"
                else f"@/*/{keys.ADMIN_SPACE}/**")
    found: set[tuple[str, str]] = set()
    with open_ros_session(endpoints, shared_memory=False, connect_timeout_s=timeout_s) as session:
        for reply in session.liveliness().get(selector, timeout=timeout_s):
            if reply.ok is None:
                continue
            key = str(reply.ok.key_expr)
            if flavour == "rmw_zenoh":
                entity = keys.parse_liveliness_key(key)
                if entity is not None and entity.kind in ("MP", "MS"):
                    found.add((entity.topic, entity.msgtype))
            else:
                parsed = keys.parse_ros2dds_liveliness_key(key)
                if parsed is not None and parsed[0] in ("MP", "MS"):
                    found.add((parsed[1], parsed[2]))
    return sorted(found)
