"""An emulated ROS 2 rover on Zenoh: publishes as rmw_zenoh (each release) or zenoh-bridge-ros2dds
do, so the `ros2` source can be tested and measured without ROS.

What it reproduces, per `crossmaps.services.bridge.ros2.keys`: data keys and CDR payloads
(made with rosbags' typestores), both attachment layouts, publisher and node liveliness tokens,
transient-local topics served from an advanced publisher's cache, Lyrical and Rolling image
publishers that stay silent until a subscription token appears (and send on `_buf_cpu` when the
token names the CPU backend), and the ros2dds layout (namespace prefix, no domain, type, hash or
attachment). `replay_bag` plays a ROS 2 bag through it; `stream_synthetic` (also
`python -m crossmaps.tools.ros2_emulator`) sends a camera at a fixed rate.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import os
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
import zenoh.ext
from rosbags.highlevel import AnyReader

from crossmaps.services.bridge.ros2 import keys
from crossmaps.shared.geometry import matrix_to_quaternion, se2_matrix
from crossmaps.shared.transport import ZenohFlags, open_session, run_router

logger = logging.getLogger(__name__)

_SENSOR_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage",
                 "sensor_msgs/msg/PointCloud2")


class EmulatedPublisher:
    """One ROS 2 publisher of the emulated rover."""

    def __init__(self, rover: EmulatedRover, topic: str, msgtype: str, transient_local: bool,
                 type_hash: str | None, entity_id: int) -> None:
        self.rover, self.topic, self.msgtype = rover, topic, msgtype
        self.transient_local = transient_local
        self.sequence_number = 0
        self.silenced = 0
        """Samples not sent because no subscription was there (Lyrical/Rolling images)."""
        self.gid = os.urandom(16)
        session, flavour = rover.session, rover.flavour
        best_effort = msgtype in _SENSOR_TYPES and not transient_local
        if flavour == "rmw_zenoh":
            self.type_hash = type_hash or keys.type_hash(rover.release, msgtype)
            self.key = keys.rmw_zenoh_key(rover.domain_id, topic, msgtype, self.type_hash)
            qos = (keys.TRANSIENT_LOCAL_QOS if transient_local
                   else keys.SENSOR_DATA_QOS if best_effort else keys.DEFAULT_QOS)
            token = keys.LivelinessEntity(
                domain_id=rover.domain_id, zid=str(session.zid()), node_id="0",
                entity_id=str(entity_id), kind="MP", enclave="/", namespace=rover.node_namespace,
                node=rover.node_name, topic=topic, msgtype=msgtype, type_hash=self.type_hash,
                qos=qos).key()
        else:
            self.type_hash = ""
            self.key = keys.ros2dds_key(rover.namespace, topic)
            token = keys.ros2dds_liveliness_key(str(session.zid()), "MP", self.key, msgtype,
                                                ":1:,1:" if transient_local else ":,:")
        self.silent_until_subscribed = (
            flavour == "rmw_zenoh" and rover.release in keys.RELEASES_SILENT_UNTIL_SUBSCRIBED
            and msgtype in keys.SILENT_TYPES and not transient_local)
        congestion = zenoh.CongestionControl.DROP if best_effort else zenoh.CongestionControl.BLOCK
        self._publishers: dict[str, Any] = {}
        if transient_local:
            self._publishers[self.key] = zenoh.ext.declare_advanced_publisher(
                session, self.key, cache=zenoh.ext.CacheConfig(max_samples=1),
                publisher_detection=True)
        else:
            suffixes = ("", f"/{keys.BUF_CPU_SUFFIX}") if self.silent_until_subscribed else ("",)
            for suffix in suffixes:
                self._publishers[self.key + suffix] = session.declare_publisher(
                    self.key + suffix, congestion_control=congestion)
        self._token = session.liveliness().declare_token(token)

    def publish(self, msg: Any) -> bool:
        """Serialise `msg` (a rosbags message of the rover's release) and send it."""
        cdr = self.rover.typestore.serialize_cdr(msg, self.msgtype)
        return self.publish_cdr(bytes(cdr))

    def publish_cdr(self, cdr: bytes, attachment: bool = True) -> bool:
        """Send CDR bytes as they are (bad ones too); False when a Lyrical/Rolling image
        publisher had no subscriber to send to."""
        targets = list(self._publishers.values())
        if self.silent_until_subscribed:
            wants = self.rover.subscription_backends(self.topic, self.msgtype)
            targets = ([self._publishers[f"{self.key}/{keys.BUF_CPU_SUFFIX}"]]
                       if keys.CPU_BACKENDS in wants else [])
            if "" in wants:
                targets.append(self._publishers[self.key])
            if not targets:
                self.silenced += 1
                return False
        extra: dict[str, bytes] = {}
        if self.rover.flavour == "rmw_zenoh":
            self.sequence_number += 1
            if attachment:
                extra["attachment"] = keys.encode_attachment(keys.Attachment(
                    self.sequence_number, time.time_ns(), self.gid), self.rover.attachment_layout)
        for publisher in targets:
            publisher.put(cdr, **extra)
        return True

    def has_subscribers(self) -> bool:
        """Whether a subscriber is there: for rmw_zenoh its token, and (what a test waits for)
        Zenoh's own matching, so that nothing sent from now on is lost on the way."""
        if self.rover.flavour == "rmw_zenoh" and not self.rover.subscription_backends(
                self.topic, self.msgtype):
            return False
        # an advanced publisher keeps its samples for late subscribers
        return self.transient_local or any(
            bool(p.matching_status.matching) for p in self._publishers.values())

    def undeclare(self) -> None:
        self._token.undeclare()
        for publisher in self._publishers.values():
            publisher.undeclare()


class EmulatedRover:
    """A ROS 2 node's publishers on a Zenoh router, as one release of rmw_zenoh (or a
    zenoh-bridge-ros2dds) shows them. A context manager."""

    def __init__(self, connect: Sequence[str], release: str = "jazzy",
                 flavour: str = "rmw_zenoh", domain_id: int = 0, namespace: str = "",
                 attachment_layout: str = "current", node_name: str = "rover",
                 shared_memory: bool = False) -> None:
        self.release = keys.check_release(release, allow_auto=False)
        if flavour not in keys.FLAVOURS:
            raise keys.Ros2KeyError(f"flavour must be one of {keys.FLAVOURS}")
        if attachment_layout not in ("current", "named"):
            raise keys.Ros2KeyError("attachment_layout must be 'current' or 'named'")
        self.flavour, self.domain_id, self.namespace = flavour, domain_id, namespace
        self.attachment_layout = attachment_layout
        self.node_name = node_name
        self.node_namespace = "/" + namespace.strip("/")
        self.typestore = keys.typestore_for(release)
        # advanced publishers (transient local) stamp their samples
        self.session = open_session(ZenohFlags(connect=tuple(connect), shared_memory=shared_memory,
                                               extra={"timestamping/enabled": "true"}))
        self.publishers: dict[str, EmulatedPublisher] = {}
        self._entity_ids = itertools.count(1)
        self._lock = threading.Lock()
        self._subscriptions: dict[str, keys.LivelinessEntity] = {}
        self._handles: list[Any] = []
        if flavour == "rmw_zenoh":
            node = keys.LivelinessEntity(
                domain_id=domain_id, zid=str(self.session.zid()), node_id="0", entity_id="0",
                kind="NN", enclave="/", namespace=self.node_namespace, node=node_name)
            self._handles.append(self.session.liveliness().declare_token(node.key()))
            self._handles.append(self.session.liveliness().declare_subscriber(
                f"{keys.ADMIN_SPACE}/{domain_id}/**", self._on_token, history=True))

    def _on_token(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        entity = keys.parse_liveliness_key(key)
        if entity is None or entity.kind != "MS":
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._subscriptions[key] = entity
            else:
                self._subscriptions.pop(key, None)

    def subscription_backends(self, topic: str, msgtype: str) -> set[str]:
        """For each subscription token of `topic`/`msgtype`: its buffer backend part, or ""."""
        with self._lock:
            return {(s.extra[-1] if s.extra else "") for s in self._subscriptions.values()
                    if s.topic == topic and s.msgtype == msgtype}

    def advertise(self, topic: str, msgtype: str, transient_local: bool = False,
                  type_hash: str | None = None) -> EmulatedPublisher:
        """A publisher of `topic` (a ROS name; relative names resolve in the namespace for
        rmw_zenoh); `type_hash` overrides the release's (another message definition)."""
        resolved = keys.resolve_topic(topic, self.namespace if self.flavour == "rmw_zenoh"
                                      else "")
        publisher = EmulatedPublisher(self, resolved, msgtype, transient_local, type_hash,
                                      next(self._entity_ids))
        self.publishers.setdefault(resolved, publisher)
        return publisher

    def wait_for_subscribers(self, timeout_s: float,
                             publishers: Sequence[EmulatedPublisher] | None = None) -> bool:
        """Wait until every (given) publisher has a subscriber; False on timeout."""
        deadline = time.monotonic() + timeout_s
        wanted = list(publishers if publishers is not None else self.publishers.values())
        while not all(p.has_subscribers() for p in wanted):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def close(self) -> None:
        for publisher in self.publishers.values():
            publisher.undeclare()
        for handle in self._handles:
            handle.undeclare()
        self.publishers.clear()
        self._handles.clear()
        self.session.close()

    def __enter__(self) -> EmulatedRover:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def replay_bag(rover: EmulatedRover, bag: Path, speed: float = 1.0,
               topics: Mapping[str, str] | None = None,
               transient_local: Sequence[str] = ("/tf_static",),
               wait_for_subscribers_s: float = 5.0) -> int:
    """Publish a ROS 2 bag's messages, CDR as recorded, paced by receive time over `speed`
    (math.inf: as fast as possible). `topics` renames (bag topic -> rover topic) and selects;
    transient-local topics are sent first. Returns the number of messages sent."""
    sent = 0
    with AnyReader([Path(bag)]) as reader:
        connections = [c for c in reader.connections if topics is None or c.topic in topics]
        publishers = {c.id: rover.advertise((topics or {}).get(c.topic, c.topic), c.msgtype,
                                            transient_local=c.topic in transient_local)
                      for c in connections}
        if not rover.wait_for_subscribers(wait_for_subscribers_s, list(publishers.values())):
            logger.warning("replay: not every topic has a subscriber")
        latched = [c for c in connections if c.topic in transient_local]
        for connection, _, raw in reader.messages(connections=latched):
            sent += publishers[connection.id].publish_cdr(bytes(raw))
        start_wall, first_ns = time.monotonic(), None
        live = [c for c in connections if c.topic not in transient_local]
        for connection, receive_ns, raw in reader.messages(connections=live):
            if first_ns is None:
                first_ns = receive_ns
            if not math.isinf(speed):
                due = start_wall + (receive_ns - first_ns) * 1e-9 / speed
                time.sleep(max(0.0, due - time.monotonic()))
            sent += publishers[connection.id].publish_cdr(bytes(raw))
    return sent


def _stamp(types: Any, stamp_s: float, frame_id: str) -> Any:
    sec = math.floor(stamp_s)
    return types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp_s - sec) * 1e9)),
        frame_id=frame_id)


def _patch_stamp(cdr: bytearray, stamp_s: float) -> bytes:
    """The header stamp sits right after the 4-byte CDR header (int32 sec, uint32 nanosec)."""
    sec = math.floor(stamp_s)
    cdr[4:8] = int(sec).to_bytes(4, "little", signed=True)
    cdr[8:12] = round((stamp_s - sec) * 1e9).to_bytes(4, "little")
    return bytes(cdr)


def _tf_message(types: Any, stamp_s: float, parent: str, child: str,
                pose: np.ndarray) -> Any:
    q = matrix_to_quaternion(pose[:3, :3])
    transform = types["geometry_msgs/msg/Transform"](
        translation=types["geometry_msgs/msg/Vector3"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        rotation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    return types["tf2_msgs/msg/TFMessage"](transforms=[types["geometry_msgs/msg/TransformStamped"](
        header=_stamp(types, stamp_s, parent), child_frame_id=child, transform=transform)])


def synthetic_base_T_camera() -> np.ndarray:
    """The synthetic rover's camera: 0.3 m ahead, 0.5 m up, looking forward (optical axes)."""
    pose = np.eye(4)
    pose[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    pose[:3, 3] = (0.3, 0.0, 0.5)
    return pose


def synthetic_odom_T_base(t_s: float) -> np.ndarray:
    """The synthetic rover's path: 0.4 m/s forward while turning at 0.2 rad/s."""
    return se2_matrix(0.4 * t_s, 0.05 * t_s, 0.2 * t_s)


def stream_synthetic(rover: EmulatedRover, frames: int, width: int = 640, height: int = 480,
                     rate_hz: float = 30.0, t0_s: float = 1_700_000_000.0,
                     wait_for_subscribers_s: float = 10.0) -> dict[str, float]:
    """A camera on a moving rover: rgb8 colour and 16UC1 depth (random, fixed content with
    fresh stamps), CameraInfo, /tf odom -> base_link, /tf_static base_link -> camera. `rate_hz`
    0 sends as fast as the link takes it. Returns what was sent and how long it took."""
    types = rover.typestore.types
    rng = np.random.default_rng(3)
    frame_id = "camera_color_optical_frame"
    header = _stamp(types, t0_s, frame_id)
    rgb = rover.advertise("camera/color/image_raw", "sensor_msgs/msg/Image")
    depth = rover.advertise("camera/aligned_depth_to_color/image_raw", "sensor_msgs/msg/Image")
    info = rover.advertise("camera/color/camera_info", "sensor_msgs/msg/CameraInfo")
    tf = rover.advertise("/tf", "tf2_msgs/msg/TFMessage")
    tf_static = rover.advertise("/tf_static", "tf2_msgs/msg/TFMessage", transient_local=True)
    image_type = types["sensor_msgs/msg/Image"]
    rgb_cdr = bytearray(rover.typestore.serialize_cdr(image_type(
        header=header, height=height, width=width, encoding="rgb8", is_bigendian=0,
        step=width * 3, data=rng.integers(0, 256, height * width * 3, dtype=np.uint8)),
        rgb.msgtype))
    depth_mm = rng.integers(300, 8000, (height, width)).astype("<u2")
    depth_cdr = bytearray(rover.typestore.serialize_cdr(image_type(
        header=header, height=height, width=width, encoding="16UC1", is_bigendian=0,
        step=width * 2, data=depth_mm.view(np.uint8).reshape(-1)), depth.msgtype))
    fx = width / 2.0
    info_msg = types["sensor_msgs/msg/CameraInfo"](
        header=header, height=height, width=width, distortion_model="plumb_bob",
        d=np.zeros(5), k=np.array([fx, 0, (width - 1) / 2, 0, fx, (height - 1) / 2, 0, 0, 1.0]),
        r=np.eye(3).reshape(-1), p=np.zeros(12), binning_x=0, binning_y=0,
        roi=types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                      do_rectify=False))
    tf_static.publish(_tf_message(types, t0_s, "base_link", frame_id, synthetic_base_T_camera()))
    if not rover.wait_for_subscribers(wait_for_subscribers_s, [rgb, depth, info, tf]):
        logger.warning("synthetic stream: not every topic has a subscriber")
    info.publish(info_msg)
    period_s = 1.0 / rate_hz if rate_hz > 0 else 0.0
    start = time.monotonic()
    sent = 0
    for i in range(frames):
        if period_s:
            time.sleep(max(0.0, start + i * period_s - time.monotonic()))
        stamp = t0_s + i / (rate_hz or 30.0)
        for t in (stamp, stamp + 0.5 / (rate_hz or 30.0)):  # odometry at twice the camera rate
            tf.publish(_tf_message(types, t, "odom", "base_link", synthetic_odom_T_base(t - t0_s)))
        sent += rgb.publish_cdr(_patch_stamp(rgb_cdr, stamp))
        depth.publish_cdr(_patch_stamp(depth_cdr, stamp + 0.003))
    return {"frames_sent": sent, "send_s": time.monotonic() - start}


def main(argv: Sequence[str] | None = None) -> int:
    """Serve a synthetic camera rover (and, with --listen, the router it publishes through)."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447")
    parser.add_argument("--listen", default=None, help="run a Zenoh router here first")
    parser.add_argument("--release", default="jazzy", choices=keys.RELEASES)
    parser.add_argument("--flavour", default="rmw_zenoh", choices=keys.FLAVOURS)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--rate-hz", type=float, default=30.0)
    parser.add_argument("--shm", action="store_true")
    parser.add_argument("--linger-s", type=float, default=2.0,
                        help="keep the router up this long after the last frame")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    stop = threading.Event()
    router = None
    if args.listen:
        router = threading.Thread(target=run_router, args=([args.listen],),
                                  kwargs={"stop": stop, "shared_memory": args.shm}, daemon=True)
        router.start()
    with EmulatedRover([args.connect], release=args.release, flavour=args.flavour,
                       shared_memory=args.shm) as rover:
        result = stream_synthetic(rover, args.frames, args.width, args.height, args.rate_hz)
        logger.info("sent %s", result)
        time.sleep(args.linger_s)
    stop.set()
    if router is not None:
        router.join(timeout=5)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
