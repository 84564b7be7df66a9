"""Geometry against hand-computed values: intrinsics, quaternions, depth scales, back-projection."""

import math

import numpy as np
import pytest

from crossmaps.shared.config import DepthSamplingConfig
from crossmaps.shared.geometry import (
    ROS_16UC1_UNITS_PER_M,
    TUM_DEPTH_UNITS_PER_M,
    GeometryError,
    Intrinsics,
    back_project,
    cell_centre,
    cell_of,
    decode_depth,
    matrix_to_quaternion,
    pose_matrix,
    quaternion_to_matrix,
    sample_depth,
    se2_matrix,
    transform_points,
    validate_pose,
    yaw_of,
)


def test_quaternion_90_deg_about_z_maps_x_to_y():
    s = math.sqrt(0.5)
    rotation = quaternion_to_matrix((0.0, 0.0, s, s))
    np.testing.assert_allclose(rotation @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(rotation @ [0, 1, 0], [-1, 0, 0], atol=1e-12)


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[3] >= 0 else -q
        np.testing.assert_allclose(matrix_to_quaternion(quaternion_to_matrix(q)), q, atol=1e-9)


def test_zero_quaternion_is_refused():
    with pytest.raises(GeometryError):
        quaternion_to_matrix((0, 0, 0, 0))


def test_depth_scales():
    raw = np.array([[5000, 0], [2500, 65535]], np.uint16)
    tum = decode_depth(raw, TUM_DEPTH_UNITS_PER_M)
    assert tum[0, 0] == pytest.approx(1.0)
    assert math.isnan(tum[0, 1])
    assert tum[1, 0] == pytest.approx(0.5)
    ros = decode_depth(np.array([[1500]], np.uint16), ROS_16UC1_UNITS_PER_M)
    assert ros[0, 0] == pytest.approx(1.5)
    metres = decode_depth(np.array([[2.25, np.nan, -1.0, np.inf]], np.float32), 1.0)
    assert metres[0, 0] == pytest.approx(2.25)
    assert np.isnan(metres[0, 1:]).all()


def test_sampling_stride_offset_and_range():
    depth = np.full((16, 16), 1.0, np.float32)
    depth[4, 4] = 0.1   # below min range
    depth[12, 4] = np.nan
    samples = sample_depth(depth, DepthSamplingConfig(stride_px=8, min_depth_m=0.2,
                                                      max_depth_m=8.0))
    # stride 8 from offset 4: pixels (4, 4), (12, 4), (4, 12), (12, 12); two are invalid.
    got = sorted(zip(samples.u_px.tolist(), samples.v_px.tolist(), strict=True))
    assert got == [(12, 4), (12, 12)]
    assert samples.z_m.tolist() == [1.0, 1.0]


def test_back_projection_hand_computed():
    intrinsics = Intrinsics(fx=500.0, fy=400.0, cx=320.0, cy=240.0, width=640, height=480)
    depth = np.full((480, 640), np.nan, np.float32)
    depth[340, 420] = 2.0  # u=420, v=340
    samples = sample_depth(depth, DepthSamplingConfig(stride_px=1))
    points = back_project(samples, intrinsics)
    # x = (420 - 320) * 2 / 500 = 0.4 ; y = (340 - 240) * 2 / 400 = 0.5
    np.testing.assert_allclose(points, [[0.4, 0.5, 2.0]])


def test_camera_optical_to_odom_and_cells():
    # Camera at (1, 2, 0.5) looking along +x of odom: optical z -> odom x, x -> -y, y -> -z.
    rotation = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = [1.0, 2.0, 0.5]
    world = transform_points(pose, np.array([[0.2, 0.1, 3.0]]))
    np.testing.assert_allclose(world, [[4.0, 1.8, 0.4]])
    cells = cell_of(world, 0.1)
    np.testing.assert_array_equal(cells, [[40, 18]])
    np.testing.assert_allclose(cell_centre(cells, 0.1), [[4.05, 1.85]])
    assert cell_of(np.array([[-0.01, -0.15]]), 0.1).tolist() == [[-1, -2]]


def test_pose_validation():
    validate_pose(pose_matrix((1, 2, 3), (0, 0, 0, 1)))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(GeometryError):
        validate_pose(bad)
    with pytest.raises(GeometryError):
        validate_pose(np.full((4, 4), np.nan))
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(GeometryError):
        validate_pose(mirror)


def test_se2_and_yaw():
    pose = se2_matrix(1.0, 0.0, math.radians(5.0))
    assert yaw_of(pose) == pytest.approx(math.radians(5.0))
    np.testing.assert_allclose(transform_points(pose, np.array([[1.0, 0.0, 0.0]])),
                               [[1 + math.cos(math.radians(5)), math.sin(math.radians(5)), 0]])


def test_intrinsics_from_fov():
    k = Intrinsics.from_fov(160, 120, 90.0)
    assert k.fx == pytest.approx(80.0)
    assert (k.cx, k.cy) == (79.5, 59.5)
    with pytest.raises(GeometryError):
        Intrinsics(fx=-1, fy=1, cx=0, cy=0, width=1, height=1)
