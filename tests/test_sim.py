"""The simulated rover world: scenario validation, ray-cast geometry, noise, dynamics, poses."""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
from typing import Any

import numpy as np
import pytest

from crossmaps.bench.components import bench_render
from crossmaps.shared.config import DepthSamplingConfig
from crossmaps.shared.geometry import (
    SampledPoints,
    back_project,
    se2_matrix,
    transform_points,
)
from crossmaps.shared.sim import (
    Renderer,
    Scenario,
    ScenarioError,
    SimWorld,
    load_scenario,
    parse_scenario,
    scenario_from_toml,
    shipped_scenarios,
)
from crossmaps.shared.sim.render import apply_sensor_model, base_T_camera
from crossmaps.shared.sim.scenario import CEILING_ID, FLOOR_ID, WALL_ID, NoiseSpec, PlacedObject

BASE: dict[str, Any] = {
    "name": "unit",
    "seed": 11,
    "world": {"size_m": [6.0, 5.0]},
    "camera": {"width": 161, "height": 121, "hfov_deg": 70.0, "height_m": 0.5,
               "pitch_deg": 0.0, "fps": 5.0},
    "rover": {"waypoints_m": [[1.0, 1.0], [5.0, 1.0], [5.0, 4.0], [1.0, 4.0]],
              "speed_mps": 1.0, "laps": 1},
    "objects": [{"class": "crate", "center_m": [4.0, 2.5], "size_m": [1.0, 1.0, 1.0]}],
    "queries": [{"text": "a crate", "class": "crate"}],
}


def _scenario(**changes: Any) -> Scenario:
    data = copy.deepcopy(BASE)
    for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
            data[section][field] = value
        else:
            data[section] = value
    return parse_scenario(data)


def _renderer(scenario: Scenario) -> Renderer:
    names = scenario.class_names
    return Renderer(scenario.camera, scenario.world, names, [scenario.colour_of(n) for n in names])


def _view_from(scenario: Scenario, x_m: float, y_m: float, yaw_rad: float = 0.0) -> Any:
    pose = se2_matrix(x_m, y_m, yaw_rad) @ base_T_camera(scenario.camera)
    return _renderer(scenario).render(pose, scenario.placed_objects(0.0))


CENTRE = (60, 80)  # row, column of the principal point of a 161 x 121 image


# --- renderer geometry --------------------------------------------------------------------------

def test_box_straight_ahead_has_exact_depth_and_label() -> None:
    scenario = _scenario()
    view = _view_from(scenario, 1.0, 2.5)
    crate = scenario.class_names.index("crate")
    assert view.class_image[CENTRE] == crate
    # The front face x = 3.5 is fronto-parallel: every pixel on it has optical depth 2.5.
    on_face = view.class_image == crate
    assert on_face.sum() > 100
    np.testing.assert_allclose(view.depth_m[on_face], 2.5, atol=1e-5)


def test_yawed_box_shows_its_corner() -> None:
    scenario = _scenario(objects=[{"class": "crate", "center_m": [4.0, 2.5],
                                   "size_m": [1.0, 1.0, 1.0], "yaw_deg": 45.0}])
    view = _view_from(scenario, 1.0, 2.5)
    assert view.depth_m[CENTRE] == pytest.approx(3.0 - math.sqrt(0.5), abs=1e-5)


def test_cylinder_straight_ahead() -> None:
    scenario = _scenario(objects=[{"class": "bin", "center_m": [4.0, 2.5],
                                   "size_m": [1.0, 1.0, 0.8], "shape": "cylinder"}],
                         queries=[])
    view = _view_from(scenario, 1.0, 2.5)
    assert view.class_image[CENTRE] == scenario.class_names.index("bin")
    assert view.depth_m[CENTRE] == pytest.approx(2.5, abs=1e-5)
    # Seen from 0.5 m up, the lid of a 0.4 m bin shows above its rim.
    low = _scenario(objects=[{"class": "bin", "center_m": [3.0, 2.5],
                              "size_m": [0.6, 0.6, 0.3], "shape": "cylinder"}], queries=[])
    lid = _view_from(low, 1.0, 2.5)
    rows = np.nonzero(lid.class_image[:, 80] == low.class_names.index("bin"))[0]
    assert rows.size > 0
    top_row = rows.min()
    # The top-most bin pixel lies on the lid, at the far rim: x = 3.3 m ahead, z = 0.3 m.
    assert lid.depth_m[top_row, 80] == pytest.approx(2.3, abs=0.05)


def test_room_class_ids_and_wall_depth() -> None:
    scenario = _scenario(objects=[], queries=[])
    assert scenario.class_names[:3] == ("floor", "wall", "ceiling")
    assert (FLOOR_ID, WALL_ID, CEILING_ID) == (0, 1, 2)
    view = _view_from(scenario, 1.0, 2.5)
    assert view.class_image[CENTRE] == WALL_ID
    assert view.depth_m[CENTRE] == pytest.approx(5.0, abs=1e-5)  # wall x = 6, camera x = 1
    assert view.class_image[-1, 80] == FLOOR_ID
    up = _scenario(objects=[], queries=[], camera__pitch_deg=60.0)
    view_up = _view_from(up, 3.0, 2.5)
    assert view_up.class_image[CENTRE] == CEILING_ID
    # Optical axis 60 degrees up from 0.5 m: the ceiling (2.5 m) is 2 / sin 60 away.
    assert view_up.depth_m[CENTRE] == pytest.approx(2.0 / math.sin(math.radians(60)), abs=1e-5)


@pytest.mark.parametrize("pitch_deg", [-10.0, -30.0, -45.0])
def test_floor_depth_for_a_pitched_camera(pitch_deg: float) -> None:
    scenario = _scenario(objects=[], queries=[], world__size_m=[20.0, 20.0],
                         camera__pitch_deg=pitch_deg,
                         rover__waypoints_m=[[5.0, 5.0], [15.0, 5.0]])
    view = _view_from(scenario, 5.0, 10.0)
    pitch = math.radians(-pitch_deg)
    assert view.class_image[CENTRE] == FLOOR_ID
    assert view.depth_m[CENTRE] == pytest.approx(0.5 / math.sin(pitch), abs=1e-5)
    # Any floor row v: the ray (0, (v - cy) / fy, 1) meets z = 0 at depth h / (sin p + t cos p).
    k = _renderer(scenario).intrinsics
    for v in (80, 100, 120):
        t = (v - k.cy) / k.fy
        expected = 0.5 / (math.sin(pitch) + t * math.cos(pitch))
        assert view.depth_m[v, 80] == pytest.approx(expected, rel=1e-5)


def test_depth_beyond_max_range_is_no_reading() -> None:
    scenario = _scenario(objects=[], queries=[], camera__max_depth_m=4.0)
    view = _view_from(scenario, 1.0, 2.5)
    assert np.isnan(view.depth_m[CENTRE])  # the wall is 5 m away
    assert view.class_image[CENTRE] == WALL_ID
    assert np.isfinite(view.depth_m[-1, 80])  # the floor just ahead


def test_rgb_is_shaded_and_textured() -> None:
    view = SimWorld("small-clean").frame(0)
    assert view.rgb.dtype == np.uint8 and view.rgb.shape == (120, 160, 3)
    for class_id in np.unique(view.class_image):
        pixels = view.rgb[view.class_image == class_id].astype(float)
        if len(pixels) > 50:
            assert pixels.std(axis=0).max() > 2.0  # not one flat colour


# --- sensor model and determinism ---------------------------------------------------------------

def test_same_scenario_gives_identical_frames() -> None:
    first = SimWorld("office-noisy")
    second = SimWorld("office-noisy")
    for seq in (0, 7, 150):
        a, b = first.frame(seq), second.frame(seq)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)  # NaNs compare equal here
        np.testing.assert_array_equal(a.class_image, b.class_image)
        np.testing.assert_array_equal(a.odom_T_camera, b.odom_T_camera)
    other = SimWorld(dataclasses.replace(load_scenario("office-noisy"), seed=99)).frame(7)
    assert not np.array_equal(other.depth_m, first.frame(7).depth_m, equal_nan=True)


def test_depth_noise_grows_with_range_and_dropouts_match() -> None:
    noisy = load_scenario("office-noisy")
    clean = dataclasses.replace(noisy, noise=NoiseSpec())
    residuals, depths, dropped, total = [], [], 0, 0
    for seq in (0, 40, 80, 120):
        a = SimWorld(noisy).frame(seq).depth_m
        b = SimWorld(clean).frame(seq).depth_m
        both = np.isfinite(a) & np.isfinite(b)
        residuals.append((a - b)[both])
        depths.append(b[both])
        dropped += int((np.isnan(a) & np.isfinite(b)).sum())
        total += int(np.isfinite(b).sum())
    r, d = np.concatenate(residuals), np.concatenate(depths)
    relative = r / d
    assert relative.std() == pytest.approx(noisy.noise.depth_sigma_per_m, rel=0.1)
    assert abs(r[d > 5].std()) > 2 * abs(r[d < 2].std())
    assert dropped / total == pytest.approx(noisy.noise.depth_dropout, rel=0.2)


def test_lighting_gain_scales_rgb() -> None:
    scenario = load_scenario("office-noisy")
    lighting = scenario.lighting
    bright = lighting.gains(lighting.period_s / 4)
    dark = lighting.gains(3 * lighting.period_s / 4)
    assert min(bright) > 1.0 > max(dark)
    view = _view_from(_scenario(), 1.0, 2.5)
    rng = np.random.default_rng(0)
    lit = apply_sensor_model(view, NoiseSpec(), bright, rng)
    dim = apply_sensor_model(view, NoiseSpec(), dark, rng)
    assert lit.rgb.astype(float).mean() > view.rgb.astype(float).mean() > dim.rgb.mean()


# --- dynamics -----------------------------------------------------------------------------------

def test_transient_objects_appear_only_in_their_window() -> None:
    world = SimWorld("dynamic")
    scenario = world.scenario
    for obj_spec in scenario.objects:
        if obj_spec.transient is None:
            continue
        window = obj_spec.transient
        class_id = world.class_names.index(obj_spec.class_name)
        seen_stamps = []
        for seq in range(world.frame_count):
            stamp = world.stamp_of(seq)
            placed = next(o for o in world.objects_at(stamp)
                          if o.class_name == obj_spec.class_name)
            assert placed.present == (window.from_s <= stamp < window.to_s)
            if (world.frame(seq).class_image == class_id).any():
                seen_stamps.append(stamp)
        assert seen_stamps, f"{obj_spec.class_name} never seen"
        assert all(window.from_s <= s < window.to_s for s in seen_stamps)


def test_move_event_moves_the_object() -> None:
    world = SimWorld("dynamic")
    event = world.scenario.events[0]
    before = next(o for o in world.objects_at(event.at_s - 0.01) if o.class_name == "chair")
    after = next(o for o in world.objects_at(event.at_s) if o.class_name == "chair")
    assert before.centre_m == world.scenario.objects[event.object_index].centre_m
    assert after.centre_m == event.to_m
    cells_before = world.class_footprint("chair", event.at_s - 0.01, 0.1)
    cells_after = world.class_footprint("chair", event.at_s, 0.1)
    assert cells_before and cells_after and not cells_before & cells_after
    assert (math.floor(event.to_m[0] / 0.1), math.floor(event.to_m[1] / 0.1)) in cells_after
    # Chair pixels after the move back-project onto the chair's new place.
    chair = world.class_names.index("chair")
    landed = []
    for seq in range(int(event.at_s * world.scenario.camera.fps), world.frame_count, 3):
        frame = world.frame(seq)
        rows, cols = np.nonzero((frame.class_image == chair) & np.isfinite(frame.depth_m))
        if rows.size:
            landed.append(_world_points(frame, rows, cols)[:, :2])
    points = np.concatenate(landed)
    assert np.linalg.norm(points - np.array(event.to_m), axis=1).max() < 0.5


def test_class_footprint_covers_the_object() -> None:
    world = SimWorld("small-clean")
    table = next(o for o in world.objects_at(0.0) if o.class_name == "table")
    resolution = 0.05
    cells = world.class_footprint("table", 0.0, resolution)
    area = table.size_m[0] * table.size_m[1]
    assert len(cells) * resolution**2 == pytest.approx(area, rel=0.15)
    centres = (np.array(sorted(cells)) + 0.5) * resolution
    assert table.footprint_contains(centres[:, 0], centres[:, 1]).mean() > 0.95
    with pytest.raises(ScenarioError):
        world.class_footprint("unicorn", 0.0, resolution)


# --- poses --------------------------------------------------------------------------------------

def _world_points(frame: Any, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    points = SampledPoints(u_px=cols.astype(np.int32), v_px=rows.astype(np.int32),
                           z_m=frame.depth_m[rows, cols].astype(np.float32))
    camera = back_project(points, frame.intrinsics)
    return transform_points(frame.map_T_odom_true @ frame.odom_T_camera, camera)


def _surface_distance(obj: PlacedObject, points: np.ndarray) -> np.ndarray:
    """Distance of points from the surface of a box or a cylinder (0 on the surface)."""
    dx, dy = points[:, 0] - obj.centre_m[0], points[:, 1] - obj.centre_m[1]
    z = points[:, 2]
    half_z = obj.size_m[2] / 2.0
    lz = np.abs(z - (obj.base_z_m + half_z)) - half_z
    if obj.shape == "cylinder":
        radial = np.hypot(dx, dy) - obj.size_m[0] / 2.0
        outside = np.hypot(np.maximum(radial, 0), np.maximum(lz, 0))
        return np.where((radial <= 0) & (lz <= 0), -np.maximum(radial, lz), outside)
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    q = np.stack([np.abs(c * dx + s * dy) - obj.size_m[0] / 2.0,
                  np.abs(-s * dx + c * dy) - obj.size_m[1] / 2.0, lz], axis=1)
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    return np.where(q.max(axis=1) <= 0, -q.max(axis=1), outside)


@pytest.mark.parametrize(("name", "rover_index", "rover_count"),
                         [("small-clean", 0, 1), ("small-clean", 1, 3),
                          ("loop-closure", 1, 2)])
def test_back_projected_pixels_land_on_their_surfaces(name: str, rover_index: int,
                                                      rover_count: int) -> None:
    scenario = load_scenario(name)
    clean = dataclasses.replace(scenario, noise=NoiseSpec())  # drift stays
    world = SimWorld(clean, rover_index=rover_index, rover_count=rover_count)
    size_x, size_y = clean.world.size_m
    sampling = DepthSamplingConfig(stride_px=4, min_depth_m=0.1, max_depth_m=20.0)
    checked = 0
    for seq in range(0, world.frame_count, max(1, world.frame_count // 12)):
        frame = world.frame(seq)
        offset = sampling.stride_px // 2
        rows, cols = np.mgrid[offset:frame.depth_m.shape[0]:sampling.stride_px,
                              offset:frame.depth_m.shape[1]:sampling.stride_px]
        rows, cols = rows.ravel(), cols.ravel()
        keep = np.isfinite(frame.depth_m[rows, cols])
        rows, cols = rows[keep], cols[keep]
        points = _world_points(frame, rows, cols)
        labels = frame.class_image[rows, cols]
        floor = labels == FLOOR_ID
        np.testing.assert_allclose(points[floor, 2], 0.0, atol=1e-4)
        wall = points[labels == WALL_ID]
        border = np.minimum.reduce([np.abs(wall[:, 0]), np.abs(wall[:, 0] - size_x),
                                    np.abs(wall[:, 1]), np.abs(wall[:, 1] - size_y)])
        assert border.max(initial=0.0) < 1e-4
        for obj in world.objects_at(frame.stamp_s):
            on = labels == frame.class_names.index(obj.class_name)
            if on.any():
                assert np.abs(_surface_distance(obj, points[on])).max() < 1e-4
                checked += 1
    assert checked > 3


def test_odom_frames_of_a_fleet() -> None:
    solo = SimWorld("small-clean")
    np.testing.assert_allclose(solo.initial_map_T_odom, np.eye(4))
    rovers = [SimWorld("small-clean", rover_index=i, rover_count=3) for i in range(3)]
    starts = [r.map_T_base_true(0)[:2, 3] for r in rovers]
    assert min(np.linalg.norm(a - b) for i, a in enumerate(starts) for b in starts[i + 1:]) > 1.0
    offsets = [r.initial_map_T_odom for r in rovers]
    assert not np.allclose(offsets[1], offsets[2]) and not np.allclose(offsets[1], np.eye(4))
    for rover in rovers:  # no drift: map<-odom is the configured one at every frame
        for seq in (0, rover.frame_count - 1):
            frame = rover.frame(seq)
            np.testing.assert_allclose(frame.map_T_odom_true, rover.initial_map_T_odom,
                                       atol=1e-9)
            np.testing.assert_allclose(frame.map_T_odom_true @ frame.odom_T_camera,
                                       rover.map_T_camera_true(seq), atol=1e-9)
            assert frame.correction is None
    frames = list(rovers[0])
    assert [f.seq for f in frames] == list(range(rovers[0].frame_count))
    assert frames[3].stamp_s == pytest.approx(3 / rovers[0].scenario.camera.fps)


def test_camera_looks_forward_and_down() -> None:
    world = SimWorld("small-clean")
    pose = world.map_T_camera_true(0)
    base = world.map_T_base_true(0)
    optical_axis = pose[:3, 2]
    heading = base[:3, 0]
    pitch = math.radians(world.scenario.camera.pitch_deg)
    assert optical_axis @ heading == pytest.approx(math.cos(pitch))
    assert optical_axis[2] == pytest.approx(math.sin(pitch))  # negative: looking down
    assert pose[:3, 0] @ base[:3, 1] == pytest.approx(-1.0)  # optical x is the body's right
    assert pose[2, 3] == pytest.approx(world.scenario.camera.height_m)


def test_drift_and_loop_closures() -> None:
    world = SimWorld("loop-closure", rover_index=1, rover_count=2)
    every = world.scenario.loop_closure.every_s
    assert every is not None
    frames = list(world)
    corrections = [f for f in frames if f.correction is not None]
    duration = world.frame_count / world.scenario.camera.fps
    assert len(corrections) == math.ceil(duration / every) - 1
    for f in corrections:
        np.testing.assert_allclose(f.correction, f.map_T_odom_true)
        assert f.stamp_s % every < 1.0 / world.scenario.camera.fps + 1e-9
    np.testing.assert_allclose(frames[0].map_T_odom_true, world.initial_map_T_odom, atol=1e-9)
    wander = np.linalg.norm(frames[-1].map_T_odom_true[:2, 3] - world.initial_map_T_odom[:2, 3])
    assert wander > 0.3
    # Odometry stays continuous: no step is longer than the rover drives in one frame.
    step_max = world.scenario.rover.speed_mps / world.scenario.camera.fps
    steps = [np.linalg.norm(b.odom_T_camera[:3, 3] - a.odom_T_camera[:3, 3])
             for a, b in itertools.pairwise(frames)]
    assert max(steps) < 1.5 * step_max


# --- scenarios ----------------------------------------------------------------------------------

def test_all_shipped_scenarios_load_and_render() -> None:
    names = shipped_scenarios()
    assert {"small-clean", "office-noisy", "dynamic", "loop-closure"} <= set(names)
    for name in names:
        world = SimWorld(name)
        frame = world.frame(0)
        camera = world.scenario.camera
        assert frame.rgb.shape == (camera.height, camera.width, 3)
        assert frame.depth_m.dtype == np.float32 and frame.depth_m.shape == frame.rgb.shape[:2]
        assert frame.class_image.dtype == np.int32
        assert frame.class_image.min() >= 0 and frame.class_image.max() < len(frame.class_names)
        assert np.isfinite(frame.depth_m).mean() > 0.5
        assert world.scenario.queries
        assert 100 <= world.frame_count <= 400


def test_office_noisy_is_cluttered_and_asks_synonyms() -> None:
    scenario = load_scenario("office-noisy")
    classes = [o.class_name for o in scenario.objects]
    assert 8 <= len(set(classes)) == len(classes) <= 10
    assert scenario.noise.label_noise == pytest.approx(0.3)
    assert scenario.world.size_m == (10.0, 8.0)
    assert any(q.text == "a seat" and q.class_name == "chair" for q in scenario.queries)
    assert any(q.text.strip("a ") != q.class_name for q in scenario.queries)


def _without(path: str) -> dict[str, Any]:
    data = copy.deepcopy(BASE)
    *parents, last = path.split(".")
    target = data
    for part in parents:
        target = target[part]
    del target[last]
    return data


def _with(path: str, value: Any) -> dict[str, Any]:
    data = copy.deepcopy(BASE)
    *parents, last = path.split(".")
    target: Any = data
    for part in parents:
        target = target[int(part)] if isinstance(target, list) else target[part]
    target[last] = value
    return data


@pytest.mark.parametrize(("data", "message"), [
    (_without("name"), "missing key 'name'"),
    (_without("world"), "missing table"),
    (_without("rover.waypoints_m"), "waypoints_m"),
    (_with("camera.hfov", 70.0), "unknown key"),
    (_with("colour", "red"), "unknown key"),
    (_with("world.size_m", [6.0, -1.0]), "positive"),
    (_with("camera.fps", "fast"), "finite number"),
    (_with("rover.waypoints_m", [[1.0, 1.0], [7.0, 1.0]]), "outside the room"),
    (_with("rover.speed_mps", 0.0), "speed_mps"),
    (_with("objects", [{"class": "crate", "center_m": [5.9, 2.5], "size_m": [0.5, 0.5, 0.5]}]),
     "does not fit inside the room"),
    (_with("objects", [{"class": "crate", "center_m": [3.0, 1.0], "size_m": [0.5, 0.5, 0.5]}]),
     "passes through"),
    (_with("objects", [{"class": "wall", "center_m": [3.0, 2.5], "size_m": [0.5, 0.5, 0.5]}]),
     "reserved"),
    (_with("objects", [{"class": "crate", "center_m": [3.0, 2.5], "size_m": [0.5, 0.5, 0.5],
                        "shape": "sphere"}]), "shape"),
    (_with("objects", [{"class": "crate", "center_m": [3.0, 2.5], "size_m": [0.5, 0.3, 0.5],
                        "shape": "cylinder"}]), "diameter"),
    (_with("objects", [{"class": "crate", "center_m": [3.0, 2.5], "size_m": [0.5, 0.5, 0.5],
                        "transient": {"from_s": 5.0, "to_s": 2.0}}]), "from_s must be < to_s"),
    (_with("events", [{"at_s": 3.0, "move": "chair", "to_m": [3.0, 2.5]}]), "no object of class"),
    (_with("events", [{"at_s": 3.0, "move": "crate", "to_m": [9.0, 2.5]}]), "does not fit"),
    (_with("queries", [{"text": "a seat", "class": "chair"}]), "no object of class 'chair'"),
    (_with("noise", {"label_noise": 1.5}), "label_noise"),
    (_with("seed", -1), "seed"),
])
def test_scenario_validation_errors(data: dict[str, Any], message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        parse_scenario(data)


def test_scenario_sources() -> None:
    assert parse_scenario(copy.deepcopy(BASE)).name == "unit"
    with pytest.raises(ScenarioError, match="not valid TOML"):
        scenario_from_toml("name = ")
    with pytest.raises(ScenarioError, match="no shipped scenario"):
        load_scenario("no-such-scenario")
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario("/nonexistent/scenario.toml")
    assert issubclass(ScenarioError, ValueError)
    scenario = load_scenario("office-noisy")
    assert scenario.colour_of("chair") == scenario.colour_of("chair")
    assert scenario.colour_of("chair") != scenario.colour_of("table")


def test_bench_render_reports_figures() -> None:
    result = bench_render("small-clean", frames=3)
    assert result["frames"] == 3 and result["width"] == 160 and result["height"] == 120
    assert float(result["frames_per_s"]) > 0


def test_loop_closures_can_publish_the_corrected_trajectory() -> None:
    world = SimWorld("loop-closure-path")
    spec = world.scenario.loop_closure
    assert spec.publish == "trajectory" and spec.every_s is not None
    frames = list(world)
    closures = [f for f in frames if f.trajectory is not None]
    assert all(f.correction is None for f in frames)
    duration = world.frame_count / world.scenario.camera.fps
    assert len(closures) == math.ceil(duration / spec.every_s) - 1
    previous = 0.0
    for f in closures:
        stamps = [stamp for stamp, _ in f.trajectory]
        # The keyframes since the last closure, every keyframe_every_s, the closure's frame last.
        assert stamps[0] == pytest.approx(previous) and stamps[-1] == f.stamp_s
        assert np.all(np.diff(stamps) > 0)
        assert np.all(np.diff(stamps)[:-1] == pytest.approx(spec.keyframe_every_s))
        for stamp, pose in f.trajectory:
            seq = round(stamp * world.scenario.camera.fps)
            np.testing.assert_allclose(pose, world.map_T_odom_true(seq))
        previous = f.stamp_s
    with pytest.raises(ScenarioError, match="publish"):
        _scenario(loop_closure={"every_s": 5.0, "publish": "poses"})
    with pytest.raises(ScenarioError, match="keyframe_every_s"):
        _scenario(loop_closure={"every_s": 5.0, "keyframe_every_s": 0.0})
