"""Bridge sources: TUM RGB-D over real frames, ROS 2 bags written here, the simulator."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from crossmaps.services.bridge.sources import (
    PoseTrack,
    SourceError,
    SourceFrame,
    available_schemes,
    open_source,
)
from crossmaps.services.bridge.sources.rosbag import StampPairer, TfTree
from crossmaps.shared import wire
from crossmaps.shared.geometry import Intrinsics, pose_matrix, se2_matrix
from tests.bags import (
    BagSpec,
    assert_frames_match_bag,
    base_T_camera,
    expected_pose,
    odom_T_base,
    write_bag,
)

TUM_DIR = Path(__file__).parent / "data" / "tum-fr1-xyz-4"


# ------------------------------------------------------------------------------------- TUM


def _index(name: str) -> list[tuple[float, str]]:
    rows = []
    for line in (TUM_DIR / name).read_text().splitlines():
        if line and not line.startswith("#"):
            stamp, path = line.split()
            rows.append((float(stamp), path))
    return rows


def _groundtruth() -> list[list[float]]:
    return [[float(v) for v in line.split()]
            for line in (TUM_DIR / "groundtruth.txt").read_text().splitlines()
            if line and not line.startswith("#")]


def _nearest(rows: list[Any], stamp: float) -> Any:
    return min(rows, key=lambda row: abs(row[0] - stamp))


def test_tum_pairs_real_frames() -> None:
    rgb_rows, depth_rows = _index("rgb.txt"), _index("depth.txt")
    with open_source(f"tum:{TUM_DIR}") as source:
        frames = list(source)
        stats = source.stats()
    assert [f.stamp_s for f in frames] == [stamp for stamp, _ in rgb_rows]
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert stats == {"rgb_frames": 4, "frames": 4, "no_depth": 0, "no_pose": 0,
                     "unreadable": 0, "size_mismatch": 0}
    for frame, (stamp, rgb_name) in zip(frames, rgb_rows, strict=True):
        bgr = cv2.imread(str(TUM_DIR / rgb_name), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(frame.rgb, bgr[:, :, ::-1])
        _, depth_name = _nearest(depth_rows, stamp)
        raw = cv2.imread(str(TUM_DIR / depth_name), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        expected = np.where(raw > 0, raw / 5000.0, np.nan)
        np.testing.assert_allclose(frame.depth_m, expected, rtol=1e-6, equal_nan=True)
        assert 0.5 < np.nanmedian(frame.depth_m) < 3.0  # an office desk at arm's length
        assert frame.depth_units_per_m == 5000.0
        assert frame.intrinsics == Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480,
                                              (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))


def test_tum_poses_match_groundtruth_lines() -> None:
    truth = _groundtruth()
    with open_source(f"tum:{TUM_DIR}", interpolate_pose=False) as source:
        nearest = list(source)
    with open_source(f"tum:{TUM_DIR}") as source:
        interpolated = list(source)
    for frame, smooth in zip(nearest, interpolated, strict=True):
        line = _nearest(truth, frame.stamp_s)
        assert abs(line[0] - frame.stamp_s) < 0.02
        np.testing.assert_allclose(frame.odom_T_camera, pose_matrix(line[1:4], line[4:8]),
                                   atol=1e-12)
        before = max((row for row in truth if row[0] <= frame.stamp_s), key=lambda r: r[0])
        after = min((row for row in truth if row[0] >= frame.stamp_s), key=lambda r: r[0])
        f = (frame.stamp_s - before[0]) / (after[0] - before[0])
        expected_t = (1 - f) * np.array(before[1:4]) + f * np.array(after[1:4])
        np.testing.assert_allclose(smooth.odom_T_camera[:3, 3], expected_t, atol=1e-9)
        assert np.linalg.norm(smooth.odom_T_camera[:3, 3] - frame.odom_T_camera[:3, 3]) < 0.005


def _tum_copy(tmp_path: Path, depth_keep: int | None = None,
              groundtruth_until_s: float | None = None) -> Path:
    root = tmp_path / "tum"
    root.mkdir()
    for folder in ("rgb", "depth"):
        (root / folder).symlink_to((TUM_DIR / folder).resolve())
    shutil.copy(TUM_DIR / "rgb.txt", root / "rgb.txt")
    depth_lines = (TUM_DIR / "depth.txt").read_text().splitlines()
    if depth_keep is not None:
        depth_lines = depth_lines[:3 + depth_keep]
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    lines = (TUM_DIR / "groundtruth.txt").read_text().splitlines()
    if groundtruth_until_s is not None:
        lines = [ln for ln in lines if ln.startswith("#") or float(ln.split()[0])
                 <= groundtruth_until_s]
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return root


def test_tum_counts_unpaired_frames(tmp_path: Path) -> None:
    rgb_rows = _index("rgb.txt")
    # keep only the first two depth images: the last colour frame's nearest depth is then 49 ms
    # away; stop the ground truth 30 ms before the third colour frame
    root = _tum_copy(tmp_path, depth_keep=3, groundtruth_until_s=rgb_rows[2][0] - 0.03)
    with open_source(f"tum:{root}") as source:
        frames = list(source)
        stats = source.stats()
    assert [f.stamp_s for f in frames] == [rgb_rows[0][0], rgb_rows[1][0]]
    assert stats["no_pose"] == 1 and stats["no_depth"] == 1 and stats["frames"] == 2
    with open_source(f"tum:{root}", max_depth_gap_s=0.015) as source:
        tight = list(source)
    depth_rows = _index("depth.txt")[:3]
    expected = [s for s, _ in rgb_rows[:2]
                if min(abs(d - s) for d, _ in depth_rows) <= 0.015]
    assert [f.stamp_s for f in tight] == expected


def test_tum_intrinsics_options_and_file(tmp_path: Path) -> None:
    with open_source(f"tum:{TUM_DIR}", fx=525.0, fy=525.0, cx=319.5, cy=239.5) as source:
        first = next(iter(source))
    assert first.intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480, ())
    toml_file = tmp_path / "camera.toml"
    toml_file.write_text("fx = 500.0\nfy = 501.0\ncx = 320.0\ncy = 240.0\n"
                         "distortion = [0.1, 0.0, 0.0, 0.0, 0.0]\n")
    json_file = tmp_path / "camera.json"
    json_file.write_text(json.dumps({"fx": 510, "fy": 511, "cx": 321, "cy": 241}))
    with open_source(f"tum:{TUM_DIR}", intrinsics_file=str(toml_file)) as source:
        assert next(iter(source)).intrinsics == Intrinsics(500.0, 501.0, 320.0, 240.0, 640, 480,
                                                           (0.1, 0.0, 0.0, 0.0, 0.0))
    with open_source(f"tum:{TUM_DIR}", intrinsics_file=str(json_file)) as source:
        assert next(iter(source)).intrinsics == Intrinsics(510, 511, 321, 241, 640, 480)
    bad = tmp_path / "bad.toml"
    bad.write_text("fx = 1.0\n")
    for options in ({"fx": 1.0}, {"intrinsics_file": str(bad)}, {"colour": True},
                    {"max_pose_gap_s": -1.0}, {"max_pose_gap_s": "soon"},
                    {"intrinsics_file": str(toml_file), "fx": 1.0,
                                               "fy": 1.0, "cx": 1.0, "cy": 1.0}):
        with pytest.raises(SourceError):
            open_source(f"tum:{TUM_DIR}", **options)


def test_tum_refuses_missing_files(tmp_path: Path) -> None:
    with pytest.raises(SourceError):
        open_source(f"tum:{tmp_path}")
    root = _tum_copy(tmp_path)
    (root / "groundtruth.txt").unlink()
    with pytest.raises(SourceError):
        open_source(f"tum:{root}")


def test_open_source_errors() -> None:
    assert {"tum", "rosbag", "sim"} <= set(available_schemes())
    for uri in ("nothing", "tum:", "ftp:somewhere"):
        with pytest.raises(SourceError):
            open_source(uri)


def test_source_frame_to_wire_round_trip() -> None:
    with open_source(f"tum:{TUM_DIR}") as source:
        frame = next(iter(source))
    message = frame.to_wire("tum-rover")
    decoded = wire.decode(wire.encode(message), wire.Frame)
    np.testing.assert_allclose(decoded.odom_T_camera_matrix(), frame.odom_T_camera)
    np.testing.assert_allclose(decoded.decode_depth_m(), frame.depth_m, equal_nan=True)
    assert np.abs(decoded.decode_rgb().astype(int) - frame.rgb).mean() < 4.0
    assert decoded.class_png is None and decoded.class_names == ()
    assert frame.correction_message("tum-rover") is None


# ------------------------------------------------------------------------------- ROS 2 bags

def _read(path: Path, **options: Any) -> tuple[list[SourceFrame], dict[str, int]]:
    with open_source(f"rosbag:{path}", **options) as source:
        frames = list(source)
        return frames, source.stats()


def test_rosbag_round_trip(tmp_path: Path) -> None:
    spec = write_bag(tmp_path / "bag", BagSpec())
    frames, stats = _read(tmp_path / "bag")
    assert stats["frames"] == 4 and stats["rgb_frames"] == 4
    assert stats["unpaired_depth"] == 1 and stats["no_pose"] == 0 and stats["no_depth"] == 0
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    assert_frames_match_bag(frames, spec)
    # the poses moved: a constant pose would also pass a sloppy check above
    assert np.linalg.norm(frames[-1].odom_T_camera[:3, 3] - frames[0].odom_T_camera[:3, 3]) > 0.2
    message = frames[1].to_wire("bag-rover")
    back = wire.decode(wire.encode(message), wire.Frame)
    np.testing.assert_allclose(back.decode_depth_m(), spec.depth_m[1], equal_nan=True)


def test_rosbag_compressed_colour(tmp_path: Path) -> None:
    spec = write_bag(tmp_path / "bag", BagSpec(rgb="jpeg"))
    frames, stats = _read(tmp_path / "bag")
    assert stats["frames"] == 4
    for frame, rgb in zip(frames, spec.rgb_images, strict=True):
        assert frame.rgb.shape == rgb.shape
        assert np.abs(frame.rgb.astype(int) - rgb).mean() < 4.0
        assert frame.rgb[12, 31, 0] > 200 and frame.rgb[12, 0, 0] < 50  # RGB order kept


def test_rosbag_missing_pose_is_counted(tmp_path: Path) -> None:
    spec = BagSpec(frames=5, odom_until_s=1000.013 + 0.2 + 0.06)
    write_bag(tmp_path / "bag", spec)
    frames, stats = _read(tmp_path / "bag")
    assert [f.seq for f in frames] == [0, 1]
    assert [f.stamp_s for f in frames] == pytest.approx(spec.stamps_s[:2])
    assert stats["no_pose"] == 3 and stats["frames"] == 2 and stats["rgb_frames"] == 5


def test_rosbag_missing_depth_is_counted(tmp_path: Path) -> None:
    spec = write_bag(tmp_path / "bag", BagSpec(drop_depth=(2,), extra_depth=False))
    frames, stats = _read(tmp_path / "bag")
    assert stats["no_depth"] == 1 and stats["unpaired_depth"] == 0
    assert [f.stamp_s for f in frames] == pytest.approx(
        [s for i, s in enumerate(spec.stamps_s) if i != 2])


def test_rosbag_pose_from_tf(tmp_path: Path) -> None:
    spec = write_bag(tmp_path / "bag", BagSpec(pose="tf"))
    frames, stats = _read(tmp_path / "bag")
    assert stats["frames"] == 4
    for frame, stamp in zip(frames, spec.stamps_s, strict=True):
        np.testing.assert_allclose(frame.odom_T_camera, expected_pose(spec, stamp), atol=1e-6)


def test_rosbag_float_depth_bgr_padding_and_option_transform(tmp_path: Path) -> None:
    spec = write_bag(tmp_path / "bag", BagSpec(rgb="bgr8", depth="32FC1", pad_bytes=4,
                                                static_tf=False, extra_depth=False))
    frames, stats = _read(tmp_path / "bag")
    assert stats["frames"] == 0 and stats["no_pose"] == 4  # no camera transform anywhere
    option = tuple(base_T_camera().reshape(-1))
    frames, stats = _read(tmp_path / "bag", base_T_camera=option, float_depth_units_per_m=5000.0)
    assert stats["frames"] == 4
    for frame, stamp, rgb, depth in zip(frames, spec.stamps_s, spec.rgb_images, spec.depth_m,
                                        strict=True):
        np.testing.assert_array_equal(frame.rgb, rgb)
        np.testing.assert_allclose(frame.depth_m, depth, rtol=1e-6, equal_nan=True)
        assert frame.depth_units_per_m == 5000.0
        np.testing.assert_allclose(frame.odom_T_camera, expected_pose(spec, stamp), atol=1e-6)


def test_rosbag_topic_options(tmp_path: Path) -> None:
    write_bag(tmp_path / "bag", BagSpec())
    for options in ({"rgb_topic": "/nope"}, {"depth_topic": "/camera/color/image_raw"},
                    {"pose_source": "sideways"}, {"typestore": "ros9"},
                    {"odom_topic": "/tf_static"}):
        with pytest.raises(SourceError):
            open_source(f"rosbag:{tmp_path / 'bag'}", **options)
    frames, _ = _read(tmp_path / "bag", camera_info_topic=None, fx=40, fy=40, cx=16, cy=12,
                      distortion=[0.1, 0.0])  # as the CLI's JSON options give them
    assert frames[0].intrinsics == Intrinsics(40.0, 40.0, 16.0, 12.0, 32, 24, (0.1, 0.0))
    frames, _ = _read(tmp_path / "bag", camera_info_topic=None, fx=40.0, fy=40.0, cx=16.0,
                      cy=12.0)
    assert frames[0].intrinsics == Intrinsics(40.0, 40.0, 16.0, 12.0, 32, 24)
    with pytest.raises(SourceError):
        open_source(f"rosbag:{tmp_path / 'missing'}")


def test_rosbag_slam_corrections_and_path_ride_on_frames(tmp_path: Path) -> None:
    # map -> odom at 0.1 s (before the first frame), a tiny change at 0.25 s (not sent), a move
    # at 0.45 s; a path of three keyframes published at 0.5 s.
    t0 = 1000.013
    first, moved = se2_matrix(1.0, 2.0, 0.3), se2_matrix(1.3, 1.8, 0.4)
    tiny = first.copy()
    tiny[0, 3] += 0.001
    truth = [se2_matrix(0.2 * k, -0.1, 0.05 * k) for k in range(3)]  # corrected map <- base
    keyframes = [(t0 + 0.1 * k, truth[k]) for k in range(3)]
    spec = write_bag(tmp_path / "bag", BagSpec(
        frames=5, map_T_odom=[(t0 - 0.1, first), (t0 + 0.25, tiny), (t0 + 0.45, moved)],
        paths=[(t0 + 0.5, keyframes)]))
    with open_source(f"rosbag:{tmp_path / 'bag'}", path_topic="/map_path") as source:
        frames = list(source)
        stats = source.stats()
    assert len(frames) == spec.frames
    carried = [(f.stamp_s, f.applies_from_s) for f in frames if f.map_T_odom is not None]
    # Each rides on the first frame at or after its stamp, valid from its own stamp.
    assert carried == [(pytest.approx(t0), pytest.approx(t0 - 0.1)),
                       (pytest.approx(t0 + 0.6), pytest.approx(t0 + 0.45))]
    assert stats["corrections"] == 2 and stats["trajectories"] == 1
    messages = [f.correction_message("bag") for f in frames if f.map_T_odom is not None]
    np.testing.assert_allclose(messages[1].map_T_odom_matrix(), moved, atol=1e-9)
    assert messages[1].applies_from_s == pytest.approx(t0 + 0.45)
    (with_path,) = [f for f in frames if f.trajectory is not None]
    assert with_path.stamp_s == pytest.approx(t0 + 0.6)
    trajectory = with_path.trajectory_message("bag")
    assert trajectory.stamp_s == pytest.approx(t0 + 0.5)
    np.testing.assert_allclose(trajectory.stamps_array(), [s for s, _ in keyframes])
    for stamp, expected, pose in zip(trajectory.stamps_array(), truth, trajectory.poses_array(),
                                     strict=True):
        # map <- odom = map <- base times the inverse of the bag's odometry at the stamp
        np.testing.assert_allclose(pose @ odom_T_base(stamp - t0), expected, atol=1e-6)


def test_stamp_pairer_is_one_to_one_and_nearest() -> None:
    pairer = StampPairer(slop_s=0.02)
    settled = []
    for stamp, kind in [(1.000, "d"), (1.005, "r"), (1.012, "d"), (1.040, "r"),
                        (1.100, "d"), (1.200, "r"), (1.300, "d")]:
        add = pairer.add_rgb if kind == "r" else pairer.add_depth
        settled += add(stamp, f"{kind}{stamp:.3f}")
    settled += pairer.flush()
    assert [(r, d) for _, r, d in settled] == [("r1.005", "d1.000"), ("r1.040", None),
                                               ("r1.200", None)]
    assert pairer.unpaired_depth == 3


def test_pose_track_interpolates_and_never_extrapolates() -> None:
    poses = [se2_matrix(0.0, 0.0, 0.0), se2_matrix(1.0, 0.0, 0.4)]
    track = PoseTrack.from_matrices([10.0, 10.1], poses)
    mid = track.at(10.025, max_gap_s=0.1)
    assert mid is not None
    np.testing.assert_allclose(mid, se2_matrix(0.25, 0.0, 0.1), atol=1e-12)
    nearest = track.at(10.025, max_gap_s=0.1, interpolate=False)
    np.testing.assert_allclose(nearest, poses[0])
    assert track.at(10.3, max_gap_s=0.1) is None and track.at(9.8, max_gap_s=0.1) is None
    np.testing.assert_allclose(track.at(10.15, max_gap_s=0.06), poses[1])  # nearest within gap
    np.testing.assert_allclose(track.at(10.1, max_gap_s=0.0), poses[1])  # exact sample


def test_tf_tree_chains_static_and_stamped() -> None:
    tree = TfTree()
    tree.add_static("base_link", "camera", base_T_camera())
    tree.add_stamped("odom", "base_link", 0.0, se2_matrix(0.0, 0.0, 0.0))
    tree.add_stamped("odom", "base_link", 1.0, se2_matrix(2.0, 0.0, 0.0))
    pose = tree.lookup("odom", "camera", 0.5, max_gap_s=0.6)
    np.testing.assert_allclose(pose, se2_matrix(1.0, 0.0, 0.0) @ base_T_camera(), atol=1e-12)
    assert tree.lookup("odom", "camera", 0.5, max_gap_s=0.4) is None
    assert tree.lookup("map", "camera", 0.5, max_gap_s=0.6) is None


# --------------------------------------------------------------------------------- simulator


def test_sim_source() -> None:
    pytest.importorskip("crossmaps.shared.sim.world")
    from crossmaps.shared.sim.world import SimWorld

    with open_source("sim:small-clean", rover_index=1, rover_count=2) as source:
        frames = list(itertools.islice(source, 2))
        stats = source.stats()
    world = SimWorld("small-clean", rover_index=1, rover_count=2)
    truth = world.frame(1)
    assert stats["frames"] == 2 and stats["total"] == len(world)
    np.testing.assert_array_equal(frames[1].rgb, truth.rgb)
    np.testing.assert_allclose(frames[1].odom_T_camera, truth.odom_T_camera)
    assert frames[1].class_names == tuple(truth.class_names)
    np.testing.assert_allclose(frames[0].map_T_odom, world.initial_map_T_odom)
    correction = frames[0].correction_message("sim-1")
    assert correction is not None and correction.applies_from_s is None
    message = frames[1].to_wire("sim-1")
    back = wire.decode(wire.encode(message), wire.Frame)
    np.testing.assert_array_equal(back.decode_class_image(), truth.class_image)
    assert back.class_names == tuple(truth.class_names)
    with pytest.raises(SourceError):
        open_source("sim:no-such-scenario")
