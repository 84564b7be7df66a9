"""Camera and map geometry shared by every service (numpy only: the rover side imports it).

Conventions (ROS REP 103/105): SI units; the camera optical frame is z forward, x right, y down;
bodies and the map are x forward, y left, z up; quaternions are (x, y, z, w); poses are 4x4
homogeneous matrices `parent_T_child` that map child coordinates into the parent frame. The
top-down grid lies in the x-y plane of its frame, with z up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.config import DepthSamplingConfig

TUM_DEPTH_UNITS_PER_M = 5000.0
ROS_16UC1_UNITS_PER_M = 1000.0
FLOAT_METRES_UNITS_PER_M = 1.0


class GeometryError(ValueError):
    """Inputs that cannot describe a camera, a pose or a depth image."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of `width` x `height`.

    `distortion` is carried (OpenCV order k1, k2, p1, p2, k3) but projection here is the ideal
    pinhole: undistort upstream when it matters.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy, *self.distortion)
        if not all(math.isfinite(v) for v in values):
            raise GeometryError("intrinsics must be finite")
        if self.fx <= 0 or self.fy <= 0:
            raise GeometryError("focal lengths must be positive")
        if self.width <= 0 or self.height <= 0:
            raise GeometryError("image size must be positive")

    def matrix(self) -> NDArray[np.float64]:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], np.float64)

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view."""
        fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(fx=fx, fy=fx, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0,
                   width=width, height=height)


def quaternion_to_matrix(q_xyzw: NDArray[np.floating] | tuple[float, ...]) -> NDArray[np.float64]:
    """Rotation matrix of a quaternion (x, y, z, w); it is normalised first."""
    x, y, z, w = (float(v) for v in q_xyzw)
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(norm) or norm < 1e-9:
        raise GeometryError("quaternion must be finite and non-zero")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(rotation: NDArray[np.floating]) -> NDArray[np.float64]:
    """Quaternion (x, y, z, w) with w >= 0 of a rotation matrix."""
    m = np.asarray(rotation, np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = math.sqrt(trace + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    quat = np.array(q)
    quat /= np.linalg.norm(quat)
    return -quat if quat[3] < 0 else quat


def slerp(q0: NDArray[np.float64], q1: NDArray[np.float64], f: float) -> NDArray[np.float64]:
    """Spherical interpolation of unit quaternions (x, y, z, w) along the shorter arc."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: the linear blend is exact to float precision
        q = q0 + f * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(min(1.0, dot))
    sin_theta = math.sin(theta)
    return (math.sin((1.0 - f) * theta) * q0 + math.sin(f * theta) * q1) / sin_theta


def pose_matrix(translation_m: NDArray[np.floating] | tuple[float, ...],
                q_xyzw: NDArray[np.floating] | tuple[float, ...]) -> NDArray[np.float64]:
    """4x4 `parent_T_child` from a translation and a quaternion (x, y, z, w)."""
    t = np.asarray(translation_m, np.float64)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise GeometryError("translation must be 3 finite numbers")
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(q_xyzw)
    pose[:3, 3] = t
    return pose


ORTHONORMAL_TOLERANCE = 1e-4
"""Largest deviation of R R^T from the identity a pose's rotation may have."""


def validate_pose(pose: NDArray[np.floating]) -> NDArray[np.float64]:
    """A finite rigid 4x4 transform, or GeometryError."""
    p = np.asarray(pose, np.float64)
    if p.shape != (4, 4):
        raise GeometryError("pose must be a finite 4x4 matrix")
    # Plain floats, unrolled: the check costs about a microsecond, and it runs once per frame.
    (a, b, c, _), (d, e, f, _), (g, h, i, _), last = rows = p.tolist()
    if not all(math.isfinite(v) for row in rows for v in row):
        raise GeometryError("pose must be a finite 4x4 matrix")
    gram_error = max(abs(a * a + b * b + c * c - 1.0), abs(d * d + e * e + f * f - 1.0),
                     abs(g * g + h * h + i * i - 1.0), abs(a * d + b * e + c * f),
                     abs(a * g + b * h + c * i), abs(d * g + e * h + f * i))
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if gram_error > ORTHONORMAL_TOLERANCE or det < 0:
        raise GeometryError("pose rotation must be orthonormal and right-handed")
    if max(abs(last[0]), abs(last[1]), abs(last[2]), abs(last[3] - 1.0)) > 1e-8:
        raise GeometryError("pose last row must be 0 0 0 1")
    return p


def se2_matrix(x_m: float, y_m: float, yaw_rad: float) -> NDArray[np.float64]:
    """A planar rigid transform as a 4x4 pose (rotation about z)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[0, 3], pose[1, 3] = x_m, y_m
    return pose


def yaw_of(pose: NDArray[np.floating]) -> float:
    """Heading of a pose about z (the top-down grid ignores roll and pitch of frame corrections)."""
    return math.atan2(float(pose[1, 0]), float(pose[0, 0]))


def decode_depth(raw: NDArray[np.generic], units_per_m: float) -> NDArray[np.float32]:
    """Metric depth from a raw depth image with an explicit scale (TUM 5000, ROS 16UC1 1000,
    float metres 1). Zero, negative and non-finite readings become NaN (no reading)."""
    if raw.ndim != 2:
        raise GeometryError(f"depth must be a 2-D image, got shape {raw.shape}")
    if not (math.isfinite(units_per_m) and units_per_m > 0):
        raise GeometryError("depth units_per_m must be a positive number")
    depth = raw.astype(np.float32) / np.float32(units_per_m)
    depth[~(depth > 0)] = np.nan  # catches 0, negatives and NaN
    depth[~np.isfinite(depth)] = np.nan
    return depth


@dataclass(frozen=True)
class SampledPoints:
    """Depth samples of one frame: pixel coordinates and optical-axis depth."""

    u_px: NDArray[np.int32]
    v_px: NDArray[np.int32]
    z_m: NDArray[np.float32]

    def __len__(self) -> int:
        return int(self.z_m.shape[0])


def sampling_grid(height_px: int, width_px: int,
                  stride_px: int) -> tuple[NDArray[np.int32], NDArray[np.int32]]:
    """Pixel coordinates (u, v) of every `stride_px`-th pixel in x and y, offset by half a
    stride so that samples sit centred in their blocks; row-major, as `sample_grid` indexes."""
    stride = stride_px
    offset = stride // 2
    v, u = np.meshgrid(np.arange(offset, height_px, stride, dtype=np.int32),
                       np.arange(offset, width_px, stride, dtype=np.int32), indexing="ij")
    return u.ravel(), v.ravel()


def sample_grid(depth_m: NDArray[np.float32],
                sampling: DepthSamplingConfig) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """The samples of `sampling_grid` whose depth lies within [min_depth_m, max_depth_m]: their
    flat indices into the grid and their depths (NaN never passes)."""
    stride = sampling.stride_px
    offset = stride // 2
    grid = np.ascontiguousarray(depth_m[offset::stride, offset::stride], np.float32).ravel()
    valid = (grid >= sampling.min_depth_m) & (grid <= sampling.max_depth_m)  # quiet on NaN
    index = np.flatnonzero(valid)
    return index, grid[index]


def sample_depth(depth_m: NDArray[np.float32], sampling: DepthSamplingConfig) -> SampledPoints:
    """The valid samples of `sampling_grid` (see `sample_grid`) with their pixel coordinates."""
    index, z = sample_grid(depth_m, sampling)
    u, v = sampling_grid(*depth_m.shape, sampling.stride_px)
    return SampledPoints(u_px=u[index], v_px=v[index], z_m=z)


def back_project(points: SampledPoints, intrinsics: Intrinsics) -> NDArray[np.float64]:
    """Points in the camera optical frame (N x 3): x = (u - cx) z / fx, y = (v - cy) z / fy."""
    z = points.z_m.astype(np.float64)
    x = (points.u_px - intrinsics.cx) * z / intrinsics.fx
    y = (points.v_px - intrinsics.cy) * z / intrinsics.fy
    return np.stack([x, y, z], axis=1)


def transform_points(parent_T_child: NDArray[np.floating],
                     points: NDArray[np.floating]) -> NDArray[np.float64]:
    """Apply a 4x4 transform to N x 3 points."""
    p = np.asarray(points, np.float64)
    return p @ parent_T_child[:3, :3].T + parent_T_child[:3, 3]


def cell_of(xy_m: NDArray[np.floating], resolution_m: float) -> NDArray[np.int64]:
    """Integer (ix, iy) of the top-down cell holding each point: floor(x / resolution)."""
    return np.floor(np.asarray(xy_m, np.float64)[..., :2] / resolution_m).astype(np.int64)


def cell_centre(cells: NDArray[np.integer], resolution_m: float) -> NDArray[np.float64]:
    """Centre in metres of integer cells (N x 2)."""
    return (np.asarray(cells, np.float64) + 0.5) * resolution_m
