"""What the page draws besides answers: rover tracks (thinning, placement through map <- odom,
headings) and the LTM's landmarks (composed as a query composes them), by hand-computed values
and against the scoring pass."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.overview import Trajectories, camera_heading, landmarks
from crossmaps.shared.config import MappingConfig

# A camera looking along +x of its odom frame: optical z = +x, x (right) = -y, y (down) = -z.
LOOKING_ALONG_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _camera(x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ LOOKING_ALONG_X
    pose[:3, 3] = (x, y, 0.4)
    return pose


def _yaw_pose(yaw: float, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:2, 3] = (x, y)
    return pose


def test_camera_heading_is_the_viewing_direction() -> None:
    assert camera_heading(_camera(0, 0)) == pytest.approx(0.0)
    assert camera_heading(_camera(0, 0, math.pi / 2)) == pytest.approx(math.pi / 2)
    assert camera_heading(_camera(0, 0, -3.0)) == pytest.approx(-3.0)
    pitched = _camera(0, 0, 0.5)
    tilt = np.eye(4)
    tilt[:3, :3] = [[1, 0, 0], [0, math.cos(0.4), -math.sin(0.4)], [0, math.sin(0.4),
                                                                   math.cos(0.4)]]
    assert camera_heading(pitched @ tilt) == pytest.approx(0.5)  # pitched down: same heading


def test_tracks_are_thinned_bounded_and_end_at_the_newest_pose() -> None:
    tracks = Trajectories(max_points=4, min_step_m=0.05, min_turn_rad=math.radians(10))
    for i in range(10):  # 2 cm steps: one point kept per 5 cm (0, 0.06, 0.12, 0.18)
        tracks.record("r", float(i), _camera(0.02 * i, 0.0))
    placed = tracks.placed("r", np.eye(4), max_points=10)
    np.testing.assert_allclose(placed.points_m[:, 0], [0.0, 0.06, 0.12, 0.18], atol=1e-12)
    assert (placed.x_m, placed.y_m, placed.stamp_s) == pytest.approx((0.18, 0.0, 9.0))
    tracks.record("r", 10.0, _camera(0.19, 0.0, math.radians(30)))  # a turn is kept
    placed = tracks.placed("r", np.eye(4), max_points=3)
    np.testing.assert_allclose(placed.points_m, [[0.18, 0.0], [0.19, 0.0]], atol=1e-12)
    assert placed.yaw_rad == pytest.approx(math.radians(30))
    assert tracks.placed("r", np.eye(4), max_points=1).points_m.shape == (1, 2)


def test_tracks_are_placed_through_the_current_map_T_odom() -> None:
    tracks = Trajectories()
    tracks.record("r", 1.0, _camera(1.0, 0.0))
    tracks.record("r", 2.0, _camera(2.0, 1.0, math.pi / 2))
    # map <- odom: a quarter turn, then 10 m along x: (x, y) -> (10 - y, x).
    placed = tracks.placed("r", _yaw_pose(math.pi / 2, 10.0, 0.0), max_points=10)
    np.testing.assert_allclose(placed.points_m, [[10.0, 1.0], [9.0, 2.0]], atol=1e-12)
    assert (placed.x_m, placed.y_m) == pytest.approx((9.0, 2.0))
    assert placed.yaw_rad == pytest.approx(math.pi)  # heading +y in odom is -x in map


def _ltm_cells(fleet: FleetMap, rover: str, cells: list[tuple[int, int]],
               weights: list[float], masks: list[int], rng: np.random.Generator) -> None:
    layer = fleet.rover(rover).ltm
    refs = layer.locate(np.array(cells), create=True)
    for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
        chunk = layer.chunks[key]
        for m, slot in zip(members, slots, strict=True):
            vector = rng.normal(size=fleet.dim)
            chunk.direction[slot] = vector / np.linalg.norm(vector)
            chunk.weight[slot] = weights[m]
            chunk.s_norm[slot] = chunk.coherence_weight[slot] = 2.0 * weights[m]
            chunk.viewpoints[slot] = masks[m]
            chunk.count[slot] = 3
        chunk.touch()


def test_landmarks_compose_rovers_by_hand() -> None:
    rng = np.random.default_rng(0)
    fleet = FleetMap(MappingConfig(), 8)
    _ltm_cells(fleet, "a", [(1, 2), (5, 5)], [1.0, 0.5], [0b1, 0b1], rng)
    _ltm_cells(fleet, "b", [(0, 2)], [2.0], [0b10], rng)
    fleet.set_map_T_odom("b", _yaw_pose(0.0, 0.1, 0.0))  # b's cell (0, 2) is the map's (1, 2)
    _ltm_cells(fleet, "c", [(2, -6)], [1.0], [0b1], rng)
    fleet.set_map_T_odom("c", _yaw_pose(math.pi / 2))  # c's (2, -6) is the map's (5, 2)
    marks = landmarks(fleet)
    assert marks.cells.tolist() == [[1, 2], [5, 2], [5, 5]]  # sorted by (iy, ix)
    # (1, 2): W = 1 + 2, two bins: min(1, (1 - exp(-3 / 2)) * (1 + 0.7 * 2 / 8)) = 0.912822
    # (5, 2): W = 1, one bin (rotated, still one): (1 - exp(-1 / 2)) * 1.0875 = 0.427898
    # (5, 5): W = 0.5, one bin: (1 - exp(-0.25)) * 1.0875 = 0.240554
    np.testing.assert_allclose(marks.confidence, [0.912822, 0.427898, 0.240554], atol=1e-6)
    origin, grid = marks.raster()
    assert origin == pytest.approx((0.1, 0.2)) and grid.shape == (4, 5)
    assert grid[0, 0] == pytest.approx(0.912822, abs=1e-6) and np.isnan(grid[0, 1])
    assert grid[3, 4] == pytest.approx(0.240554, abs=1e-6)
    assert np.isfinite(grid).sum() == 3


def test_landmark_confidence_is_the_scoring_pass_confidence() -> None:
    """Differential: the composed LTM confidence equals what a query over the LTM computes."""
    rng = np.random.default_rng(4)
    fleet = FleetMap(MappingConfig(), 16)
    for rover, yaw, shift in (("a", 0.0, (0.0, 0.0)), ("b", 0.3, (0.55, -0.2)),
                              ("c", math.pi / 2, (1.0, 1.0))):
        cells = rng.integers(-40, 40, (300, 2))
        cells = np.unique(cells, axis=0)
        _ltm_cells(fleet, rover, [tuple(c) for c in cells], rng.uniform(0.2, 6.0, len(cells)),
                   rng.integers(1, 256, len(cells)).tolist(), rng)
        fleet.set_map_T_odom(rover, _yaw_pose(yaw, *shift))
    marks = landmarks(fleet)
    scores = fleet.scores(rng.normal(size=16), "ltm")
    order = np.lexsort((scores.cells[:, 0], scores.cells[:, 1]))
    assert np.array_equal(marks.cells, scores.cells[order])
    np.testing.assert_allclose(marks.confidence, scores.confidence[order], rtol=1e-6)


def test_an_empty_ltm_has_no_landmarks() -> None:
    fleet = FleetMap(MappingConfig(), 8)
    fleet.rover("a")
    marks = landmarks(fleet)
    assert len(marks) == 0 and marks.raster()[1].shape == (0, 0)


def test_kept_points_go_to_the_map_file_once_and_come_back() -> None:
    tracks = Trajectories(min_step_m=0.05)
    for i in range(6):
        tracks.record("r", float(i), _camera(0.03 * i, 0.0))
    rows = tracks.take_unsaved()
    assert [r[:3] for r in rows] == [("r", 0.0, 0.0), ("r", 2.0, 0.06), ("r", 4.0, 0.12)]
    assert tracks.take_unsaved() == []
    tracks.record("r", 6.0, _camera(0.18, 0.0))
    assert [r[1] for r in tracks.take_unsaved()] == [6.0]
    restored = Trajectories()
    restored.restore("r", [r[1:] for r in rows])
    placed = restored.placed("r", np.eye(4), max_points=10)
    np.testing.assert_allclose(placed.points_m[:, 0], [0.0, 0.06, 0.12], atol=1e-12)
    assert placed.stamp_s == 4.0
