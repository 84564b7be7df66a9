"""The live ROS 2 source: wire formats of every release, and an emulated rover on a real router.

The emulator (`crossmaps.tools.ros2_emulator`) publishes as rmw_zenoh Humble..Rolling
and zenoh-bridge-ros2dds do; bags written here with rosbags are replayed through it on a Zenoh
router on 127.0.0.1 (multicast off) and must come out of `ros2:` as the bag's frames.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from zenoh.ext import Int64, z_serialize

from crossmaps.services.bridge.ros2 import keys
from crossmaps.services.bridge.sources import SourceError, open_source
from crossmaps.services.bridge.sources.ros2 import Ros2Source, list_topics, open_ros_session
from crossmaps.services.bridge.sources.rosbag import TfTree
from crossmaps.shared.geometry import pose_matrix, se2_matrix
from crossmaps.shared.transport import run_router
from crossmaps.tools.procs import free_port
from crossmaps.tools.ros2_emulator import EmulatedRover, replay_bag
from tests.bags import (
    TYPESTORE,
    BagSpec,
    T,
    assert_frames_match_bag,
    base_T_camera,
    header_msg,
    odom_T_base,
    path_msg,
    transform_msg,
    write_bag,
)

IMAGE = "sensor_msgs/msg/Image"
TF = "tf2_msgs/msg/TFMessage"
JAZZY_IMAGE_HASH = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
"""What `ros2 topic info -v` prints for sensor_msgs/msg/Image on Jazzy."""
FAILURES = ("no_depth", "no_pose", "no_camera_info", "bad_image", "bad_cdr", "size_mismatch",
            "type_hash_mismatch", "no_attachment", "bad_attachment", "lost_samples",
            "duplicates", "dropped_queue_full", "bad_transform", "unexpected_type")


# --------------------------------------------------------------------------- formats (offline)


def test_types_keys_and_hashes() -> None:
    assert keys.dds_type(IMAGE) == "sensor_msgs::msg::dds_::Image_"
    assert keys.ros_type("tf2_msgs::msg::dds_::TFMessage_") == TF
    for bad in ("Image", "sensor_msgs/Image"):
        with pytest.raises(keys.Ros2KeyError):
            keys.dds_type(bad)
    assert keys.type_hash("jazzy", IMAGE) == JAZZY_IMAGE_HASH
    assert keys.type_hash("humble", IMAGE) == "TypeHashNotSupported"
    assert keys.accepted_type_hashes("jazzy", IMAGE) == {JAZZY_IMAGE_HASH}
    assert keys.accepted_type_hashes("auto", IMAGE) == {JAZZY_IMAGE_HASH, "TypeHashNotSupported"}
    key = keys.rmw_zenoh_key(0, "/rover1/camera/image_raw", IMAGE, JAZZY_IMAGE_HASH)
    assert key == f"0/rover1/camera/image_raw/sensor_msgs::msg::dds_::Image_/{JAZZY_IMAGE_HASH}"
    parse = keys.parse_rmw_zenoh_key
    assert parse(key, 0, "/rover1/camera/image_raw", IMAGE) == JAZZY_IMAGE_HASH
    assert parse(key + "/_buf_cpu", 0, "/rover1/camera/image_raw", IMAGE) == JAZZY_IMAGE_HASH
    assert parse(key + "/_buf_cuda", 0, "/rover1/camera/image_raw", IMAGE) is None
    assert parse(key, 1, "/rover1/camera/image_raw", IMAGE) is None
    assert parse(key, 0, "/rover1/camera", IMAGE) is None
    assert keys.rmw_zenoh_subscription_key(3, "/tf", TF) == (
        "3/tf/tf2_msgs::msg::dds_::TFMessage_/*/**")
    assert keys.resolve_topic("camera/image_raw", "/rover1") == "/rover1/camera/image_raw"
    assert keys.resolve_topic("/tf", "/rover1") == "/tf"
    assert keys.resolve_topic("odom/", "") == "/odom"
    for bad in ("", "/", "a//b", "a*b", "~/x", "a b"):
        with pytest.raises(keys.Ros2KeyError):
            keys.resolve_topic(bad)
    assert keys.ros2dds_key("/rover2", "/camera/image_raw") == "rover2/camera/image_raw"
    assert keys.ros2dds_key("", "/tf") == "tf"


def test_attachment_layouts_are_those_of_the_releases() -> None:
    gid = bytes(range(16))
    attachment = keys.Attachment(15, 1_700_000_000_123_456_789, gid)
    current = keys.encode_attachment(attachment)
    assert current == z_serialize((Int64(15), Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert len(current) == 33 and current[16] == 0x10
    named = keys.encode_attachment(attachment, "named")
    assert len(named) == 77 and named.startswith(bytes.fromhex("0f736571"))
    assert keys.parse_attachment(current) == attachment == keys.parse_attachment(named)
    for bad in (b"", bytes(33), named[:-1], named.replace(b"source_gid", b"source_gix"),
                current + b"\x00", b"\x0fsequence_number"):
        with pytest.raises(keys.Ros2KeyError):
            keys.parse_attachment(bad)
    with pytest.raises(keys.Ros2KeyError):
        keys.encode_attachment(attachment, "other")


@given(seq=st.integers(-2**63, 2**63 - 1), stamp=st.integers(-2**63, 2**63 - 1),
       gid=st.binary(min_size=16, max_size=16), layout=st.sampled_from(["current", "named"]))
def test_attachment_round_trip(seq: int, stamp: int, gid: bytes, layout: str) -> None:
    attachment = keys.Attachment(seq, stamp, gid)
    assert keys.parse_attachment(keys.encode_attachment(attachment, layout)) == attachment


def test_liveliness_tokens() -> None:
    entity = keys.LivelinessEntity(
        domain_id=0, zid="aabbcc", node_id="0", entity_id="3", kind="MP", enclave="/",
        namespace="/", node="camera", topic="/rover1/camera/image_raw", msgtype=IMAGE,
        type_hash=JAZZY_IMAGE_HASH, qos=keys.SENSOR_DATA_QOS)
    key = entity.key()
    assert key == ("@ros2_lv/0/aabbcc/0/3/MP/%/%/camera/%rover1%camera%image_raw/"
                   f"sensor_msgs::msg::dds_::Image_/{JAZZY_IMAGE_HASH}/2::,5:,:,:,,")
    assert keys.parse_liveliness_key(key) == entity
    subscription = keys.parse_liveliness_key(key.replace("/MP/", "/MS/") + "/backends:cpu:")
    assert subscription is not None and subscription.extra == ("backends:cpu:",)
    node = keys.parse_liveliness_key("@ros2_lv/7/aabbcc/1/1/NN/%/%rover1/driver")
    assert node is not None and (node.domain_id, node.namespace, node.node) == (
        7, "/rover1", "driver")
    for bad in ("@ros2_lv/0/z/0/3/XX/%/%/n/%t/sensor_msgs::msg::dds_::Image_/h/q",
                "@ros2_lv/0/z/0/3/MP/%/%/n/%t", "@other/0/z/0/3/MP/%/%/n/%t/a::msg::dds_::B_/h/q",
                "@ros2_lv/0/z/0/3/MP/%/%/n/%t/not_a_type/h/q"):
        assert keys.parse_liveliness_key(bad) is None
    dds_token = keys.ros2dds_liveliness_key("zid1", "MP", "rover2/camera/image_raw", IMAGE, "q")
    assert dds_token == "@/zid1/@ros2_lv/MP/rover2§camera§image_raw/sensor_msgs§msg§Image/q"
    assert keys.parse_ros2dds_liveliness_key(dds_token) == (
        "MP", "/rover2/camera/image_raw", IMAGE)


def test_bounded_tf_tree() -> None:
    with pytest.raises(SourceError):
        TfTree(max_samples_per_link=1)
    tree = TfTree(max_samples_per_link=3)
    for i in range(5):
        tree.add_stamped("odom", "base_link", float(i), se2_matrix(float(i), 0.0, 0.0))
    assert tree.lookup("odom", "base_link", 0.0, max_gap_s=0.5) is None  # dropped
    pose = tree.lookup("odom", "base_link", 3.5, max_gap_s=0.5)
    assert pose is not None and pose[0, 3] == pytest.approx(3.5)


def test_options_are_checked_before_connecting() -> None:
    bad_options: list[dict[str, Any]] = [
        {"flavour": "dds"}, {"release": "iron"}, {"fx": 500.0}, {"pose_source": "gps"},
        {"base_T_camera": [1.0] * 16}, {"domain_id": 300}, {"max_frames": 0},
        {"rgb_type": "png"}, {"duration_s": -1.0}, {"rgb_topic": "bad//name"},
        {"connect": "tcp/127.0.0.1:1"}, {"tf_topic": "/tf", "tf_static_topic": "/tf"},
        {"colour": "x"}]
    for options in bad_options:
        with pytest.raises(SourceError):
            open_source("ros2:tcp/127.0.0.1:2", **options)


# ------------------------------------------------------------------------ on a real router


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """A Zenoh router on loopback for this module's rovers and sources."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    thread = threading.Thread(target=run_router, args=([endpoint],), kwargs={"stop": stop},
                              daemon=True)
    thread.start()
    with open_ros_session([endpoint], connect_timeout_s=10.0):  # up and accepting
        pass
    yield endpoint
    stop.set()
    thread.join(timeout=5)


def _iterate_while(source: Ros2Source, action: Any) -> list[Any]:
    """Run `action` (the rover's side) in a thread while the source is read to its end."""
    errors: list[BaseException] = []

    def run() -> None:
        try:
            action()
        except BaseException as exc:  # re-raised in the test's thread
            errors.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    frames = list(source)
    thread.join(timeout=10)
    if errors:
        raise errors[0]
    return frames


def _assert_bag_frames(frames: list[Any], spec: BagSpec, stats: dict[str, int]) -> None:
    assert stats["frames"] == 4 and stats["rgb_frames"] == 4 and stats["depth_frames"] == 5
    assert stats["unpaired_depth"] == 1  # the bag's extra depth image
    assert {k: stats[k] for k in FAILURES} == dict.fromkeys(FAILURES, 0)
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert_frames_match_bag(frames, spec)
    assert all(frame.map_T_odom is None for frame in frames)
    assert np.linalg.norm(frames[-1].odom_T_camera[:3, 3] - frames[0].odom_T_camera[:3, 3]) > 0.2


RELEASE_CASES = [  # rover release, attachment layout, source `release`, pose in the bag
    ("humble", "named", "humble", "odom"),
    ("humble", "current", "auto", "tf"),
    ("jazzy", "named", "jazzy", "tf"),
    ("jazzy", "current", "auto", "odom"),
    ("kilted", "current", "kilted", "tf"),
    ("lyrical", "current", "lyrical", "odom"),
    ("rolling", "current", "auto", "tf"),
]


@pytest.mark.integration
@pytest.mark.parametrize(("release", "layout", "source_release", "pose"), RELEASE_CASES)
def test_bag_through_emulated_rover(router: str, tmp_path: Path, release: str, layout: str,
                                    source_release: str, pose: str) -> None:
    spec = write_bag(tmp_path / "bag", BagSpec(pose=pose))
    domain = RELEASE_CASES.index((release, layout, source_release, pose)) + 10
    buf_cpu: list[str] = []
    with EmulatedRover([router], release=release, domain_id=domain,
                       attachment_layout=layout) as rover, \
            open_ros_session([router]) as observer:
        spy = observer.declare_subscriber(f"{domain}/**/_buf_cpu",
                                          lambda s: buf_cpu.append(str(s.key_expr)))
        with open_source(f"ros2:{router}", domain_id=domain, release=source_release,
                         pose_source=pose, idle_timeout_s=0.5, duration_s=20.0) as source:
            frames = _iterate_while(source, lambda: replay_bag(rover, tmp_path / "bag", speed=4))
            stats = source.stats()
        spy.undeclare()
        assert sum(p.silenced for p in rover.publishers.values()) == 0
    _assert_bag_frames(frames, spec, stats)
    if release in ("lyrical", "rolling"):  # images came on the CPU buffer key, as asked
        assert len(buf_cpu) == 9 and all("::Image_/RIHS01_" in key for key in buf_cpu)
    else:
        assert buf_cpu == []


@pytest.mark.integration
def test_bag_through_ros2dds_bridge(router: str, tmp_path: Path) -> None:
    spec = write_bag(tmp_path / "bag", BagSpec(pose="tf"))
    with EmulatedRover([router], release="jazzy", flavour="ros2dds",
                       namespace="/rover2") as rover:
        with open_source(f"ros2:{router}", flavour="ros2dds", namespace="/rover2",
                         idle_timeout_s=0.5, duration_s=20.0) as source:
            frames = _iterate_while(source, lambda: replay_bag(rover, tmp_path / "bag", speed=4))
            stats = source.stats()
        assert rover.publishers["/tf"].key == "rover2/tf"
        topics = list_topics(router, flavour="ros2dds", timeout_s=2.0)
    _assert_bag_frames(frames, spec, stats)
    assert ("/rover2/camera/color/image_raw", IMAGE) in topics
    assert ("/rover2/tf_static", TF) in topics


@pytest.mark.integration
def test_list_topics(router: str) -> None:
    with EmulatedRover([router], release="kilted", domain_id=5, namespace="/rover1") as rover:
        rover.advertise("camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage")
        rover.advertise("/tf_static", TF, transient_local=True)
        with EmulatedRover([router], release="kilted", domain_id=6) as other:
            other.advertise("/odom", "nav_msgs/msg/Odometry")
            topics = list_topics(router, domain_id=5, timeout_s=2.0)
    assert topics == [("/rover1/camera/color/image_raw/compressed",
                       "sensor_msgs/msg/CompressedImage"), ("/tf_static", TF)]


def _image(stamp_s: float, encoding: str = "rgb8", value: int = 0) -> Any:
    channels = {"rgb8": 3, "16UC1": 2}[encoding]
    data = np.full(24 * 32 * channels, value, np.uint8)
    return T[IMAGE](header=header_msg(stamp_s, "camera_color_optical_frame"), height=24,
                    width=32, encoding=encoding, is_bigendian=0, step=32 * channels, data=data)


def _camera_info(stamp_s: float) -> Any:
    return T["sensor_msgs/msg/CameraInfo"](
        header=header_msg(stamp_s, "camera_color_optical_frame"), height=24, width=32,
        distortion_model="plumb_bob", d=np.zeros(5),
        k=np.array([30.0, 0, 15.5, 0, 31.0, 11.5, 0, 0, 1]), r=np.eye(3).reshape(-1),
        p=np.zeros(12), binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                  do_rectify=False))


def _tf(stamp_s: float, parent: str, child: str, pose: np.ndarray) -> Any:
    return T[TF](transforms=[T["geometry_msgs/msg/TransformStamped"](
        header=header_msg(stamp_s, parent), child_frame_id=child, transform=transform_msg(pose))])


class _Camera:
    """The publishers of a small camera rover, for scripted tests."""

    def __init__(self, rover: EmulatedRover, static: bool = True) -> None:
        self.rover = rover
        self.rgb = rover.advertise("camera/color/image_raw", IMAGE)
        self.depth = rover.advertise("camera/aligned_depth_to_color/image_raw", IMAGE)
        self.info = rover.advertise("camera/color/camera_info", "sensor_msgs/msg/CameraInfo",
                                    transient_local=True)
        self.tf = rover.advertise("/tf", TF)
        self.tf_static = rover.advertise("/tf_static", TF, transient_local=True)
        if static:
            self.publish_static()

    def publish_static(self) -> None:
        """CameraInfo and base <- camera on /tf_static (both kept for late subscribers)."""
        self.info.publish(_camera_info(0.0))
        self.tf_static.publish(_tf(0.0, "base_link", "camera_color_optical_frame",
                                   base_T_camera()))

    def odom(self, stamp_s: float) -> None:
        self.tf.publish(_tf(stamp_s, "odom", "base_link", odom_T_base(stamp_s)))

    def frame(self, stamp_s: float) -> None:
        self.rgb.publish(_image(stamp_s))
        self.depth.publish(_image(stamp_s + 0.003, "16UC1"))


@pytest.mark.integration
def test_bad_samples_and_missing_transforms_are_counted(router: str) -> None:
    with EmulatedRover([router], release="jazzy", domain_id=30) as rover, \
            open_source(f"ros2:{router}", domain_id=30, release="jazzy", pose_wait_s=0.3,
                        idle_timeout_s=0.5, duration_s=20.0) as source:
        camera = _Camera(rover)

        def script() -> None:
            assert rover.wait_for_subscribers(5.0)
            for t in np.arange(-0.1, 0.36, 0.05):  # odometry stops at 0.35 s
                camera.odom(float(t))
            camera.frame(0.0)
            other = rover.advertise("camera/color/image_raw", IMAGE,
                                    type_hash="RIHS01_" + "0" * 64)
            other.publish(_image(0.05))  # another message definition
            camera.rgb.publish_cdr(b"\x00\x01\x00\x00" + b"\xff" * 8)  # bad CDR
            camera.tf.publish_cdr(b"\x00\x01\x00\x00\x05")
            good = bytes(TYPESTORE.serialize_cdr(_image(9.0, "16UC1"), IMAGE))
            camera.depth.publish_cdr(good, attachment=False)  # rmw_zenoh drops these
            rover.session.put(camera.rgb.key, good, attachment=b"\x01\x02")
            for stamp in (0.1, 0.2, 0.6, 0.7):
                camera.frame(stamp)
                time.sleep(0.01)

        frames = _iterate_while(source, script)
        stats = source.stats()
    assert [f.stamp_s for f in frames] == pytest.approx([0.0, 0.1, 0.2])
    for frame in frames:
        np.testing.assert_allclose(frame.odom_T_camera,
                                   odom_T_base(frame.stamp_s) @ base_T_camera(), atol=1e-6)
    assert stats["no_pose"] == 2 and stats["frames"] == 3
    assert stats["bad_cdr"] == 2 and stats["type_hash_mismatch"] == 1
    assert stats["no_attachment"] == 1 and stats["bad_attachment"] == 1
    assert stats["lost_samples"] == 1  # the depth publisher's sample without attachment
    assert stats["no_depth"] == 0 and stats["unpaired_depth"] == 0


@pytest.mark.integration
def test_a_frame_waits_for_its_camera_info_and_static_transform(router: str) -> None:
    # A new subscriber fetches CameraInfo and /tf_static from the publishers' caches, and the
    # first live images may come first (as they did under load in CI): the frame waits.
    with EmulatedRover([router], release="jazzy", domain_id=34) as rover, \
            open_source(f"ros2:{router}", domain_id=34, release="jazzy", pose_wait_s=2.0,
                        idle_timeout_s=0.5, duration_s=20.0) as source:
        camera = _Camera(rover, static=False)

        def script() -> None:
            assert rover.wait_for_subscribers(5.0)
            for t in np.arange(-0.1, 0.26, 0.05):
                camera.odom(float(t))
            camera.frame(0.0)
            camera.depth.publish(_image(0.05, "16UC1"))  # a later depth settles the pair
            time.sleep(0.3)  # the frame is paired and its odometry known, but not its camera
            camera.publish_static()
            camera.frame(0.1)

        frames = _iterate_while(source, script)
        stats = source.stats()
    assert [f.stamp_s for f in frames] == pytest.approx([0.0, 0.1])
    assert stats["no_pose"] == 0 and stats["no_camera_info"] == 0
    assert stats["unpaired_depth"] == 1


@pytest.mark.integration
def test_slam_correction_rides_on_frames_when_it_changes(router: str) -> None:
    first = se2_matrix(1.0, 2.0, 0.3)
    tiny = pose_matrix((1.001, 2.0, 0.0), (0.0, 0.0, math.sin(0.15), math.cos(0.15)))
    moved = se2_matrix(1.2, 1.9, 0.35)
    with EmulatedRover([router], release="jazzy", domain_id=31) as rover, \
            open_source(f"ros2:{router}", domain_id=31, release="jazzy", pose_wait_s=0.3,
                        idle_timeout_s=0.5, duration_s=20.0) as source:
        camera = _Camera(rover)

        def script() -> None:
            assert rover.wait_for_subscribers(5.0)
            for t in np.arange(-0.1, 1.2, 0.05):
                camera.odom(float(t))
            for i, correction in enumerate((first, tiny, moved)):
                camera.tf.publish(_tf(0.3 * i, "map", "odom", correction))
                for j in range(3):
                    camera.frame(0.3 * i + 0.1 * j)
                    time.sleep(0.05)
            camera.frame(0.9)

        frames = _iterate_while(source, script)
        stats = source.stats()
    assert len(frames) == 10
    emitted = [f.map_T_odom for f in frames if f.map_T_odom is not None]
    assert len(emitted) == 2 and stats["corrections"] == 2  # the tiny change is not sent
    np.testing.assert_allclose(emitted[0], first, atol=1e-9)
    np.testing.assert_allclose(emitted[1], moved, atol=1e-9)
    for frame in frames:  # the correction leaves the odometry alone
        np.testing.assert_allclose(frame.odom_T_camera,
                                   odom_T_base(frame.stamp_s) @ base_T_camera(), atol=1e-6)


@pytest.mark.integration
def test_a_slam_path_becomes_a_trajectory_correction(router: str) -> None:
    # Keyframes at 0.0, 0.2 and 0.4 s, re-optimised: map <- base there. The source divides each
    # by the odometry it kept for that stamp: map <- odom at the keyframes.
    truth = {0.2 * k: se2_matrix(0.3 * k, 0.05, 0.1 * k) for k in range(3)}
    with EmulatedRover([router], release="jazzy", domain_id=35) as rover, \
            open_source(f"ros2:{router}", domain_id=35, release="jazzy", pose_wait_s=0.3,
                        idle_timeout_s=0.5, duration_s=20.0, path_topic="map_path",
                        odometry_trail_step_s=0.05) as source:
        camera = _Camera(rover)
        path = rover.advertise("map_path", "nav_msgs/msg/Path")

        def script() -> None:
            assert rover.wait_for_subscribers(5.0)
            for t in np.arange(-0.1, 1.0, 0.05):
                camera.odom(float(t))
            camera.frame(0.1)
            time.sleep(0.1)
            path.publish(path_msg(0.5, sorted(truth.items())))
            time.sleep(0.1)
            for t in (0.6, 0.7):
                camera.frame(t)
                time.sleep(0.05)

        frames = _iterate_while(source, script)
        stats = source.stats()
    assert [f.stamp_s for f in frames] == pytest.approx([0.1, 0.6, 0.7])
    assert frames[0].trajectory is None and frames[2].trajectory is None
    message = frames[1].trajectory_message("rover")
    assert stats["trajectories"] == 1 and stats["path_poses_without_odometry"] == 0
    assert message.stamp_s == pytest.approx(0.5)
    np.testing.assert_allclose(message.stamps_array(), sorted(truth))
    for stamp, pose in zip(message.stamps_array(), message.poses_array(), strict=True):
        np.testing.assert_allclose(pose @ odom_T_base(stamp), truth[round(stamp, 1)],
                                   atol=1e-6)


@pytest.mark.integration
def test_lyrical_images_wait_for_a_subscription(router: str) -> None:
    received: list[str] = []
    with EmulatedRover([router], release="lyrical", domain_id=32) as rover, \
            open_ros_session([router]) as observer:
        spy = observer.declare_subscriber("32/**", lambda s: received.append(str(s.key_expr)))
        camera = _Camera(rover)
        time.sleep(0.2)
        assert camera.rgb.publish(_image(0.0)) is False and camera.rgb.silenced == 1
        assert camera.tf.publish(_tf(0.0, "odom", "base_link", odom_T_base(0.0)))
        # a plain subscriber elsewhere (no buffer backend): the publisher sends on both keys
        plain = keys.LivelinessEntity(
            domain_id=32, zid="0123456789abcdef", node_id="0", entity_id="1", kind="MS",
            enclave="/", namespace="/", node="viewer", topic=camera.rgb.topic, msgtype=IMAGE,
            type_hash=camera.rgb.type_hash, qos=keys.SENSOR_DATA_QOS)
        token = observer.liveliness().declare_token(plain.key())
        with open_source(f"ros2:{router}", domain_id=32, release="lyrical", pose_wait_s=0.3,
                         idle_timeout_s=0.5, duration_s=20.0) as source:
            def script() -> None:
                assert rover.wait_for_subscribers(5.0)
                time.sleep(0.1)  # the plain token too
                for t in np.arange(-0.1, 0.5, 0.05):
                    camera.odom(float(t))
                for i in range(3):
                    assert camera.rgb.publish(_image(0.1 * i, value=10 * i))
                    camera.depth.publish(_image(0.1 * i + 0.003, "16UC1"))
                    time.sleep(0.01)

            frames = _iterate_while(source, script)
            stats = source.stats()
        token.undeclare()
        spy.undeclare()
    rgb_keys = [k for k in received if k.startswith("32/camera/color/image_raw/")]
    assert len(rgb_keys) == 6 and sum(k.endswith("/_buf_cpu") for k in rgb_keys) == 3
    depth_keys = [k for k in received if k.startswith("32/camera/aligned_depth_to_color/")]
    assert len(depth_keys) == 3 and all(k.endswith("/_buf_cpu") for k in depth_keys)
    assert [int(f.rgb[0, 0, 0]) for f in frames] == [0, 10, 20]
    assert stats["duplicates"] == 3  # each colour image once more, on the plain key


@pytest.mark.integration
def test_unreachable_router_is_an_error() -> None:
    with pytest.raises(SourceError):
        open_source(f"ros2:tcp/127.0.0.1:{free_port()}", connect_timeout_s=0.3)


@pytest.mark.integration
def test_close_ends_an_idle_iteration(router: str) -> None:
    source = open_source(f"ros2:{router}", domain_id=33)
    frames: list[Any] = []
    reader = threading.Thread(target=lambda: frames.extend(source))
    reader.start()
    time.sleep(0.3)
    source.close()
    reader.join(timeout=10)
    assert not reader.is_alive() and frames == []
    source.close()  # twice is harmless
