"""One map for a fleet: rovers in their own odom frames, and loop-closure corrections that move
fused evidence without re-encoding."""

import math

import numpy as np
import pytest

from crossmaps.services.encoder.embedder import FrameForEncoding
from crossmaps.services.encoder.oracle import LabelOracleEmbedder
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.fusion import ProjectedFrame, fuse_frame
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import Intrinsics, se2_matrix
from crossmaps.shared.sim.world import SimWorld
from crossmaps.shared.tiles import TileLayout

SCENARIO = "small-clean"


@pytest.fixture(scope="module")
def oracle():
    return LabelOracleEmbedder()


def _drive(fleet, oracle, world, rover_id, frames, stride=2):
    layout = None
    for seq in range(0, min(frames, world.frame_count), stride):
        frame = world.frame(seq)
        if layout is None:
            layout = TileLayout.from_config(fleet.config.tiling, frame.intrinsics.width,
                                            frame.intrinsics.height)
        tiles = oracle.embed_tiles([FrameForEncoding(frame.rgb, frame.class_image,
                                                     frame.class_names, frame.stamp_s)], layout)[0]
        fleet.integrate(rover_id, frame.stamp_s, frame.depth_m, frame.intrinsics,
                        frame.odom_T_camera, tiles, layout)


def _distance_to(obj, x, y):
    x0, y0, x1, y1 = obj.footprint_bounds()
    return math.hypot(max(x0 - x, 0, x - x1), max(y0 - y, 0, y - y1))


def _object(world, class_name):
    return next(o for o in world.objects_at(1e9) if o.class_name == class_name)


def test_correction_moves_landmarks_by_the_transform(oracle):
    world = SimWorld(SCENARIO)
    fleet = FleetMap(MappingConfig(), oracle.dim)
    _drive(fleet, oracle, world, "r0", frames=world.frame_count, stride=1)
    query = oracle.embed_text(["a cabinet"])[0]
    before = fleet.query(query, "ltm", top_k=1).targets[0]
    assert _distance_to(_object(world, "cabinet"), before.x_m, before.y_m) < 0.5

    cells_before = fleet.scores(query, "ltm").cells
    correction = se2_matrix(1.0, 0.0, math.radians(5.0))
    fleet.set_map_T_odom("r0", correction @ fleet.rovers["r0"].map_T_odom)
    after = fleet.query(query, "ltm", top_k=1).targets[0]
    expected = correction[:2, :2] @ [before.x_m, before.y_m] + correction[:2, 3]
    # The same landmark, re-placed: the top-1 moved by the transform (up to which of the
    # cabinet's equally good cells wins after resampling) ...
    assert math.hypot(after.x_m - expected[0], after.y_m - expected[1]) < 0.3
    moved = _object(world, "cabinet")
    centre = correction[:2, :2] @ moved.centre_m + correction[:2, 3]
    assert math.hypot(after.x_m - centre[0], after.y_m - centre[1]) < 0.6
    # ... every landmark cell now sits where the transform puts its old centre (within half a
    # cell's diagonal, the resampling), with no re-encoding: only map<-odom changed.
    res = fleet.config.fusion.resolution_m
    old_centres = (cells_before + 0.5) * res @ correction[:2, :2].T + correction[:2, 3]
    new_centres = (fleet.scores(query, "ltm").cells + 0.5) * res
    gaps = np.linalg.norm(new_centres[:, None, :] - old_centres[None, :, :], axis=2).min(axis=1)
    assert np.all(gaps <= res * math.sqrt(2) / 2 + 1e-9)


def test_two_rovers_in_different_odom_frames_agree_on_one_object(oracle):
    fleet = FleetMap(MappingConfig(), oracle.dim)
    worlds = [SimWorld(SCENARIO, rover_index=i, rover_count=2) for i in range(2)]
    assert not np.allclose(worlds[0].initial_map_T_odom, worlds[1].initial_map_T_odom)
    for i, world in enumerate(worlds):
        fleet.set_map_T_odom(f"r{i}", world.initial_map_T_odom)
        _drive(fleet, oracle, world, f"r{i}", frames=world.frame_count, stride=3)
    query = oracle.embed_text(["a chair"])[0]
    chair = _object(worlds[0], "chair")
    for i in range(2):
        alone = FleetMap(fleet.config, fleet.dim)
        alone.rovers = {f"r{i}": fleet.rovers[f"r{i}"]}
        alone.last_update_s = fleet.last_update_s
        target = alone.query(query, "stm", top_k=1).targets[0]
        assert _distance_to(chair, target.x_m, target.y_m) < 0.5, f"rover {i} alone"
    shared = fleet.query(query, "fused", top_k=1).targets[0]
    assert _distance_to(chair, shared.x_m, shared.y_m) < 0.5
    # Their evidence lands in the same map cells: the composed map is much smaller than the sum.
    stm_cells = len(fleet.scores(query, "stm"))
    assert stm_cells < 0.8 * sum(len(r.stm) for r in fleet.rovers.values())
    # A wrong placement of rover 1's odom frame puts its chair elsewhere: the placement, not
    # luck, is what makes the two rovers agree.
    fleet.set_map_T_odom("r1", se2_matrix(-2.0, 1.5, math.radians(60)))
    wrong = FleetMap(fleet.config, fleet.dim)
    wrong.rovers = {"r1": fleet.rovers["r1"]}
    wrong.last_update_s = fleet.last_update_s
    misplaced = wrong.query(query, "stm", top_k=1).targets[0]
    assert _distance_to(chair, misplaced.x_m, misplaced.y_m) > 0.5


def test_other_rovers_viewpoints_count_toward_promotion(oracle):
    # Each rover alone sees a place from one side only; together they see it from two (in
    # one burst: bins alone promote here, min_passes_by_bins 1).
    config = MappingConfig().replace(promotion={"min_passes_by_bins": 1})
    fleet = FleetMap(config, 4)
    fusion = config.fusion
    e = np.array([[1.0, 0, 0, 0]], np.float32)
    for rover, camera in (("a", [1.0, 0.05]), ("b", [0.05, 1.0])):
        layer = fleet.rover(rover).stm
        frame = ProjectedFrame(0.0, np.array([[0, 0]] * 20), np.zeros(20, np.int64),
                               np.full(20, 1.0), e, np.array(camera))
        result = fuse_frame(layer, frame, fusion)
    fleet._promote(fleet.rovers["b"].track.live, result, 0.0)
    assert len(fleet.rovers["b"].ltm) == 1
    alone = FleetMap(config, 4)
    alone.rovers = {"b": fleet.rovers["b"]}
    alone.rovers["b"].ltm = type(alone.rovers["b"].ltm)(4, fusion.resolution_m,
                                                        fusion.chunk_cells)
    alone._promote(alone.rovers["b"].track.live, result, 0.0)
    assert len(alone.rovers["b"].ltm) == 0


def _seen_once(fleet, rover, stamp, cells, direction=(1.0, 0, 0, 0)):
    """Rover `rover` sees `cells` from one bearing (bin 0), 10 points of confidence 1 each."""
    points = [list(c) for c in cells for _ in range(10)]
    frame = ProjectedFrame(stamp, np.array(points), np.zeros(len(points), np.int64),
                           np.full(len(points), 1.0), np.array([direction], np.float32),
                           np.array([1.0, 0.05]))
    return fuse_frame(fleet.rover(rover).stm, frame, fleet.config.fusion)


@pytest.mark.parametrize("radius,earlier,direction,min_passes,promoted", [
    (1, [(0, 0)], (1.0, 0, 0, 0), 2, True),  # a neighbour's pass counts
    (0, [(0, 0)], (1.0, 0, 0, 0), 2, False),  # the same cell only
    (1, [(3, 0)], (1.0, 0, 0, 0), 2, False),  # two cells away
    (2, [(3, 0)], (1.0, 0, 0, 0), 2, True),
    (1, [(0, 0)], (0.6, 0.8, 0, 0), 2, False),  # cos 0.6 < pass_agreement_cos
    (1, [(0, 0), (1, 1)], (1.0, 0, 0, 0), 3, False),  # one pass in two cells counts once
    (1, [(0, 0)], (1.0, 0, 0, 0), 3, False),
])
def test_another_layers_pass_counts_from_a_neighbouring_cell(radius, earlier, direction,
                                                             min_passes, promoted):
    # Rover a saw `earlier` cells at t = 0, rover b sees (1, 0) at t = 20 (pass_gap_s 10 s
    # later), both from one bearing: b's cell has one bin and its own one pass, so it is
    # promoted by passes only if a pass of a within `radius` cells agrees with it (passes 2,
    # bins + passes - 1 = 2; confidence 1 - exp(-10 / 2) > 0.4 from b's own points).
    config = MappingConfig().replace(fusion={"pass_radius_cells": radius},
                                     promotion={"min_passes": min_passes})
    fleet = FleetMap(config, 4)
    _seen_once(fleet, "a", 0.0, earlier, direction)
    result = _seen_once(fleet, "b", 20.0, [(1, 0)])
    fleet._promote(fleet.rovers["b"].track.live, result, 20.0)
    assert (len(fleet.rovers["b"].ltm) == 1) == promoted


@pytest.mark.parametrize("earlier,promoted", [((31, 5), False), ((32, 6), True)])
def test_a_neighbouring_pass_counts_only_inside_the_cells_map_chunk(earlier, promoted):
    # As above, b sees (32, 5), the first cell of chunk (1, 0) (32 cells a chunk): a's pass
    # one cell west lies in chunk (0, 0) and does not count (a shard holding chunk (1, 0)
    # alone could not see it), a's pass one cell north does.
    config = MappingConfig().replace(fusion={"pass_radius_cells": 1})
    assert config.fusion.chunk_cells == 32
    fleet = FleetMap(config, 4)
    _seen_once(fleet, "a", 0.0, [earlier])
    result = _seen_once(fleet, "b", 20.0, [(32, 5)])
    fleet._promote(fleet.rovers["b"].track.live, result, 20.0)
    assert (len(fleet.rovers["b"].ltm) == 1) == promoted


def _one_pass_config():
    """float32 storage, and bins alone promote (min_passes_by_bins 1): `_see` is one pass."""
    return MappingConfig().replace(fusion={"embedding_dtype": "float32"},
                                   promotion={"min_passes_by_bins": 1})


def _see(fleet, rover, stamp, direction, cells=((0, 0),), height_m=0.8):
    """Rover `rover` sees `cells` with embedding `direction` from two bearings (bins 0 and 2),
    20 points of confidence 1 each, the highest `height_m` above the floor, and promotes what
    qualifies."""
    e = np.array([direction], np.float32)
    layer = fleet.rover(rover).stm
    for camera in ([1.0, 0.05], [0.05, 1.0]):
        points = [list(c) for c in cells for _ in range(10)]
        frame = ProjectedFrame(stamp, np.array(points), np.zeros(len(points), np.int64),
                               np.full(len(points), 1.0), e, np.array(camera),
                               height_m=np.linspace(0.0, height_m, len(points)))
        result = fuse_frame(layer, frame, fleet.config.fusion)
    fleet._promote(fleet.rovers[rover].track.live, result, stamp)


def _ltm_landmark(fleet, rover):
    data = fleet.rovers[rover].ltm.gather()
    return data["direction"][0], float(data["s_norm"][0])


@pytest.mark.parametrize("dtype", ["float32", "int8"])
def test_a_contradicting_promotion_retires_another_layers_landmark(dtype):
    # Rover a holds a landmark e0 at cell (0, 0); 10 minutes later (a's STM long decayed) rover
    # b sees the same place confidently from two bins holding e1 (cos 0.6 < contradiction_cos
    # 0.7): a's landmark is emptied, so the composed LTM answers e1 there, not the sum of
    # both. int8 storage compares the decoded directions (the codes' dot product is ~76).
    fleet = FleetMap(_one_pass_config().replace(fusion={"embedding_dtype": dtype}), 4)
    _see(fleet, "a", 0.0, [1.0, 0, 0, 0])
    assert _ltm_landmark(fleet, "a")[1] > 0
    _see(fleet, "b", 600.0, [0.6, 0.8, 0, 0])
    assert fleet.retired_landmarks == 1
    assert _ltm_landmark(fleet, "a")[1] == 0.0
    np.testing.assert_allclose(_ltm_landmark(fleet, "b")[0], [0.6, 0.8, 0, 0], atol=1e-2)
    scores = fleet.scores(np.array([1.0, 0, 0, 0]), "ltm")
    assert scores.cells.tolist() == [[0, 0]]
    assert scores.cosine.tolist() == pytest.approx([0.6], abs=1e-2)


def test_an_agreeing_promotion_keeps_another_layers_landmark():
    # The same with e1 at cos 0.8 with e0 (>= contradiction_cos): both landmarks stay and add.
    fleet = FleetMap(_one_pass_config(), 4)
    _see(fleet, "a", 0.0, [1.0, 0, 0, 0])
    _see(fleet, "b", 600.0, [0.8, 0.6, 0, 0])
    assert fleet.retired_landmarks == 0
    assert _ltm_landmark(fleet, "a")[1] > 0 and _ltm_landmark(fleet, "b")[1] > 0


def _look_along_x(fleet, rover, depths_m, first_stamp_s=1.0):
    """Rover `rover`'s camera stands 1 m up at the origin looking along +x, one frame per
    depth (the same everywhere in the image), with no points, stamped first_stamp_s + i;
    returns each frame's miss count of the first landmark of rover a."""
    intrinsics = Intrinsics(fx=100.0, fy=100.0, cx=50.0, cy=40.0, width=100, height=80)
    camera = np.eye(4)
    camera[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    camera[2, 3] = 1.0
    misses = []
    for i, depth in enumerate(depths_m):
        frame = ProjectedFrame(first_stamp_s + i, np.zeros((0, 2), np.int64),
                               np.zeros(0, np.int64),
                               np.zeros(0), np.zeros((1, 4), np.float32), np.zeros(2),
                               depth_m=np.full((80, 100), depth, np.float32),
                               intrinsics=intrinsics, layer_T_camera=camera)
        fleet.integrate_projected(rover, frame, camera)
        misses.append(int(fleet.rovers["a"].ltm.gather()["passes"][0]))
    return misses


def test_a_landmark_seen_through_three_times_in_a_row_is_retired():
    # Rover a holds a landmark 0.8 m tall (and STM evidence) at cell (20, 0), centre
    # (2.05, 0.05) at 0.1 m. Rover b's camera stands 1 m up at the origin looking along +x:
    # the column's samples at 0.25-1.5 m lie 2.05 m ahead (optical z) at u = 48, v = 77 ... 16.
    # A depth of 5 m everywhere sees through all six (5 > 2.05 + 0.1 + 0.03 * 2.05), three
    # of them below the top: a miss; a depth of 2.05 m ends at them: something stands there,
    # the count starts again. Three misses in a row retire the landmark and empty a's STM.
    config = _one_pass_config().replace(promotion={"retire_after_misses": 3})
    fleet = FleetMap(config, 4)
    _see(fleet, "a", 0.0, [1.0, 0, 0, 0], cells=((20, 0),))
    assert _ltm_landmark(fleet, "a")[1] > 0
    assert float(fleet.rovers["a"].ltm.gather()["top_m"][0]) == pytest.approx(0.8, abs=1e-3)
    assert _look_along_x(fleet, "b", [5.0, 5.0, 2.05, 5.0, 5.0, 5.0]) == [1, 2, 0, 1, 2, 0]
    assert fleet.retired_landmarks == 1
    assert _ltm_landmark(fleet, "a")[1] == 0.0
    assert float(fleet.rovers["a"].stm.gather()["s_norm"][0]) == 0.0


@pytest.mark.parametrize("look_at_s,withdrawn", [(4.0, True), (5.0, False)])
def test_a_landmark_promoted_by_a_frame_that_sees_through_it_is_withdrawn(look_at_s, withdrawn):
    # Rover a promotes a landmark at (20, 0) at 4 s (one promotion: count 1, last seen 4 s).
    # A frame of the same stamp sees through its column (depth 5 m, as in the test above): the
    # place is empty now, so the landmark is withdrawn at that first miss, alone: a's STM
    # there stays (it is not evidence of a removal yet). Seen through a second later, it was
    # judged by no frame of its promotion: one miss, kept, as retire_after_misses (2) says.
    config = _one_pass_config().replace(promotion={"retire_after_misses": 2})
    fleet = FleetMap(config, 4)
    _see(fleet, "a", 4.0, [1.0, 0, 0, 0], cells=((20, 0),))
    assert _look_along_x(fleet, "b", [5.0], first_stamp_s=look_at_s) == [0 if withdrawn else 1]
    assert (_ltm_landmark(fleet, "a")[1] == 0.0) == withdrawn
    assert fleet.retired_landmarks == int(withdrawn)
    assert _holds(fleet.rovers["a"].stm) == {(20, 0): True}


@pytest.mark.parametrize("other_height_m,top_m", [(None, 0.1), (0.8, 0.8), (0.05, 0.1)])
def test_a_landmark_promoted_with_other_layers_support_stands_as_high_as_they_saw(
        other_height_m, top_m):
    # Rover a saw the cell (5, 0) from one bearing (not promoted), its points up to
    # other_height_m; rover b then sees its foot, points up to 0.1 m, from two bearings and
    # promotes it, a's evidence supporting. The landmark's top is the highest of the views
    # that made it: a's 0.8 m (so seeing through its column can judge it), b's 0.1 m where a
    # saw lower or nothing.
    fleet = FleetMap(_one_pass_config(), 4)
    if other_height_m is not None:
        frame = ProjectedFrame(0.0, np.array([(5, 0)] * 10), np.zeros(10, np.int64),
                               np.full(10, 1.0), np.array([[1.0, 0, 0, 0]], np.float32),
                               np.array([1.0, 0.05]),
                               height_m=np.full(10, other_height_m, np.float32))
        fuse_frame(fleet.rover("a").stm, frame, fleet.config.fusion)
        assert len(fleet.rovers["a"].ltm) == 0
    _see(fleet, "b", 1.0, [1.0, 0, 0, 0], cells=((5, 0),), height_m=0.1)
    assert float(fleet.rovers["b"].ltm.gather()["top_m"][0]) == pytest.approx(top_m, abs=1e-3)


def _holds(layer):
    """Per cell of a layer, whether it holds evidence."""
    data = layer.gather()
    return {tuple(c): float(n) > 0
            for c, n in zip(data["cells"].tolist(), data["s_norm"], strict=True)}


def test_the_low_landmarks_of_the_same_thing_near_a_retired_one_go_with_it():
    # Rover a holds a landmark 0.8 m tall at (20, 0) and, 0.1 m high (its foot: floor points
    # that took its label), the same thing at (21, 0) and (22, 0), within miss_spill_cells (2)
    # of it, and at (23, 0), three cells away, and another thing, low, at (19, 0). Retiring
    # (20, 0) by misses takes (21, 0) and (22, 0) with it: near it, lower than every sample,
    # cos 1 >= contradiction_cos. (19, 0) holds another thing (cos 0), (23, 0) is too far:
    # both stay.
    config = _one_pass_config().replace(promotion={"retire_after_misses": 2})
    fleet = FleetMap(config, 4)
    same, other = [1.0, 0, 0, 0], [0, 1.0, 0, 0]
    _see(fleet, "a", 0.0, same, cells=((20, 0),))
    _see(fleet, "a", 0.0, same, cells=((21, 0), (22, 0), (23, 0)), height_m=0.1)
    _see(fleet, "a", 0.0, other, cells=((19, 0),), height_m=0.1)
    _look_along_x(fleet, "b", [5.0, 5.0])
    assert fleet.retired_landmarks == 3
    kept = _holds(fleet.rovers["a"].ltm)
    assert kept == {(19, 0): True, (20, 0): False, (21, 0): False, (22, 0): False,
                    (23, 0): True}
    assert _holds(fleet.rovers["a"].stm) == kept  # the STM of the same thing there is emptied too


def test_low_stm_evidence_of_the_same_thing_near_a_retired_landmark_is_emptied():
    # STM evidence at (21, 0), 0.1 m high, of the thing retired at (20, 0), not promoted (one
    # bearing only): emptied with it, so it cannot promote the thing back; another thing's
    # there is kept.
    config = _one_pass_config().replace(promotion={"retire_after_misses": 2})
    fleet = FleetMap(config, 4)
    _see(fleet, "a", 0.0, [1.0, 0, 0, 0], cells=((20, 0),))
    layer = fleet.rover("a").stm
    for cell, direction in (((21, 0), [1.0, 0, 0, 0]), ((19, 0), [0, 1.0, 0, 0])):
        frame = ProjectedFrame(0.0, np.array([cell] * 10), np.zeros(10, np.int64),
                               np.full(10, 1.0), np.array([direction], np.float32),
                               np.array([1.0, 0.05]), height_m=np.full(10, 0.1, np.float32))
        fuse_frame(layer, frame, fleet.config.fusion)
    _look_along_x(fleet, "b", [5.0, 5.0])
    assert _holds(fleet.rovers["a"].stm) == {(19, 0): True, (20, 0): False, (21, 0): False}
    assert len(fleet.rovers["a"].ltm) == 1  # (21, 0) never was a landmark


@pytest.mark.parametrize("height_m,misses", [(0.2, [0, 0, 0]), (0.3, [1, 2, 0])])
def test_a_flat_landmark_is_not_judged_by_the_free_space_above_it(height_m, misses):
    # The same landmark, its evidence 0.2 m high (a rug): every sample (0.25 m and up) lies
    # above it, so seeing through the column says nothing and it is never retired. 0.3 m tall
    # (a toolbox), the sample at 0.25 m lies below its top: judged, retired at the third miss.
    config = _one_pass_config().replace(promotion={"retire_after_misses": 3})
    fleet = FleetMap(config, 4)
    _see(fleet, "a", 0.0, [1.0, 0, 0, 0], cells=((20, 0),), height_m=height_m)
    assert _look_along_x(fleet, "b", [5.0, 5.0, 5.0]) == misses
    assert fleet.retired_landmarks == (height_m > 0.25)


def _empty_frame(stamp_s: float) -> ProjectedFrame:
    return ProjectedFrame(stamp_s, np.zeros((0, 2), np.int64), np.zeros(0, np.int64),
                          np.zeros(0), np.zeros((1, 4), np.float32), np.zeros(2))


def test_a_drift_fix_gives_the_rate_and_the_pose_error_after_it():
    # A placement before the first frame is no fix. The camera then moves 1 m a frame along
    # x: after 4 frames (3 m) a correction shifts the map <- odom by 0.3 m in y, moving the
    # camera's map position 0.3 m: drift 0.3 / 3 = 0.1 a metre. Two frames later (2 m more)
    # the pose may be 0.2 m off; the next fix, 1 m after, of 0.05 m: 0.05 a metre.
    fleet = FleetMap(MappingConfig(), 4)
    fleet.set_map_T_odom("a", se2_matrix(5.0, 0.0, 0.0))
    rover = fleet.rovers["a"]
    assert rover.drift_per_m == 0.0

    def drive(x: float) -> None:
        camera = np.eye(4)
        camera[0, 3] = x
        fleet.integrate_projected("a", _empty_frame(x), camera)

    for x in range(4):
        drive(float(x))
    assert rover.odometer_m == pytest.approx(3.0) and rover.pose_error_m() == 0.0
    fleet.correct("a", se2_matrix(5.0, 0.3, 0.0), None, 3.5)
    assert rover.drift_per_m == pytest.approx(0.1) and rover.fixed_at_m == pytest.approx(3.0)
    drive(4.0)
    drive(5.0)
    assert rover.pose_error_m() == pytest.approx(0.2)
    drive(6.0)
    fleet.correct("a", se2_matrix(5.0, 0.35, 0.0), None, 6.5)
    assert rover.drift_per_m == pytest.approx(0.05 / 3.0)
    fleet.correct("a", se2_matrix(5.0, 0.35, 0.0), None, 6.6)  # the same again: no fix
    assert rover.drift_per_m == pytest.approx(0.05 / 3.0)


def test_a_rover_whose_pose_may_have_drifted_too_far_judges_no_landmark():
    # As the test above it, but rover b's pose may be 1 m off (> miss_max_pose_error_m 0.25):
    # seeing through the landmark's place counts nothing.
    config = _one_pass_config().replace(promotion={"retire_after_misses": 1})
    fleet = FleetMap(config, 4)
    _see(fleet, "a", 0.0, [1.0, 0, 0, 0], cells=((20, 0),))
    b = fleet.rover("b")
    b.drift_per_m, b.fixed_at_m, b.odometer_m = 1.0, 0.0, 1.0
    intrinsics = Intrinsics(fx=100.0, fy=100.0, cx=50.0, cy=40.0, width=100, height=80)
    camera = np.eye(4)
    camera[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    camera[2, 3] = 1.0
    frame = ProjectedFrame(1.0, np.zeros((0, 2), np.int64), np.zeros(0, np.int64),
                           np.zeros(0), np.zeros((1, 4), np.float32), np.zeros(2),
                           depth_m=np.full((80, 100), 5.0, np.float32),
                           intrinsics=intrinsics, layer_T_camera=camera)
    fleet.integrate_projected("b", frame, camera)
    assert fleet.retired_landmarks == 0 and _ltm_landmark(fleet, "a")[1] > 0
    b.odometer_m = 0.1  # 0.1 m of possible error: judged, with margins 0.1 m wider
    fleet.integrate_projected("b", frame, camera)
    assert fleet.retired_landmarks == 1
