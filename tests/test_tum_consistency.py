"""Real data: two TUM RGB-D frames back-projected with their ground-truth poses agree on where the
static surfaces are (the geometry chain decode -> sample -> back-project -> pose -> cell holds)."""

from pathlib import Path

import cv2
import numpy as np

from crossmaps.shared.config import DepthSamplingConfig
from crossmaps.shared.geometry import (
    TUM_DEPTH_UNITS_PER_M,
    Intrinsics,
    back_project,
    cell_of,
    decode_depth,
    pose_matrix,
    sample_depth,
    transform_points,
)

DATA = Path(__file__).parent / "data" / "tum-fr1-xyz-pair"
# TUM's published calibration of freiburg1's colour camera (distortion ignored).
FR1 = Intrinsics(fx=517.3, fy=516.5, cx=318.6, cy=255.3, width=640, height=480)


def _rows(name):
    return [ln.split() for ln in (DATA / name).read_text().splitlines()
            if ln and not ln.startswith("#")]


def _frames():
    truth = np.array([[float(x) for x in row] for row in _rows("groundtruth.txt")])
    out = []
    for stamp, rel in _rows("depth.txt"):
        raw = cv2.imread(str(DATA / rel), cv2.IMREAD_UNCHANGED)
        row = truth[np.argmin(np.abs(truth[:, 0] - float(stamp)))]
        out.append((decode_depth(raw, TUM_DEPTH_UNITS_PER_M), pose_matrix(row[1:4], row[4:8])))
    return out


def _points(depth, pose):
    samples = sample_depth(depth, DepthSamplingConfig(stride_px=4, min_depth_m=0.2,
                                                      max_depth_m=4.0))
    return transform_points(pose, back_project(samples, FR1))


def _shared_fraction(a, b, resolution_m):
    cells_a = {tuple(c) for c in cell_of(a, resolution_m).tolist()}
    cells_b = cell_of(b, resolution_m).tolist()
    return np.mean([tuple(c) in cells_a for c in cells_b])


def test_static_surfaces_land_in_the_same_cells():
    (depth_a, pose_a), (depth_b, pose_b) = _frames()
    moved = np.linalg.norm(pose_a[:3, 3] - pose_b[:3, 3])
    assert moved > 0.2  # the camera really moved between the two frames
    a, b = _points(depth_a, pose_a), _points(depth_b, pose_b)
    agreeing = _shared_fraction(a, b, 0.10)
    # The second frame's points, placed with its own pose, fall in cells the first frame filled.
    assert agreeing > 0.9
    # Placing the second frame with the FIRST frame's pose (ignoring the motion) breaks that:
    # the geometry, not the scene's size, is what makes them agree.
    wrong = _shared_fraction(a, _points(depth_b, pose_a), 0.10)
    assert wrong < agreeing - 0.15
