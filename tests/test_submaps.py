"""Submaps: evidence anchored to the trajectory, corrections that honour their time and bend it,
rovers not placed yet, and the single layer they reduce to when nothing corrects them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crossmaps.services.encoder.embedder import FrameForEncoding
from crossmaps.services.encoder.oracle import LabelOracleEmbedder
from crossmaps.services.mapper import scoring, submaps
from crossmaps.services.mapper.cells import CellLayer
from crossmaps.services.mapper.fleet import FleetMap, merge_layer
from crossmaps.services.mapper.fusion import ProjectedFrame, fuse_frame, promote
from crossmaps.services.mapper.overview import Trajectories
from crossmaps.shared.config import SubmapConfig
from crossmaps.shared.geometry import matrix_to_quaternion, se2_matrix, slerp
from crossmaps.shared.sim.scenario import scenario_from_toml
from crossmaps.shared.sim.world import SimWorld
from crossmaps.shared.tiles import TileLayout
from crossmaps.tools.evaluation import landmark_error_m
from tests.helpers import random_frame, small_config

DIM = 8
FIELDS = ("cells", "cosine", "coherence", "confidence", "heat", "rank")


def _frames(count: int, seed: int = 0, config=None):
    config = config or small_config()
    rng = np.random.default_rng(seed)
    themes = rng.normal(size=(3, DIM))
    out = []
    for i in range(count):
        depth, intrinsics, pose, emb, layout = random_frame(rng, config, DIM)
        pose[:2, 3] += (0.3 * i, 0.1 * i)  # the camera travels
        out.append((0.5 * i, depth, intrinsics, pose, 0.5 * emb + themes[i % 3], layout))
    return out


def _scores_equal(a: scoring.CellScores, b: scoring.CellScores) -> None:
    order_a = np.lexsort(a.cells.T[::-1])
    order_b = np.lexsort(b.cells.T[::-1])
    for field in FIELDS:
        np.testing.assert_array_equal(getattr(a, field)[order_a], getattr(b, field)[order_b],
                                      err_msg=field)


# ---------------------------------------------------------------------------------------------
# The pure parts: interpolation, displacement, boundaries.


def test_slerp_and_interpolated_pose_by_hand():
    # Halfway from yaw 0 to yaw 90 degrees is yaw 45 degrees; translation halfway, linearly.
    a, b = se2_matrix(0.0, 0.0, 0.0), se2_matrix(2.0, -4.0, math.pi / 2)
    middle = submaps.interpolate_pose(np.array([10.0, 12.0]), [a, b], 11.0)
    np.testing.assert_allclose(middle, se2_matrix(1.0, -2.0, math.pi / 4), atol=1e-12)
    quarter = submaps.interpolate_pose(np.array([10.0, 12.0]), [a, b], 10.5)
    np.testing.assert_allclose(quarter, se2_matrix(0.5, -1.0, math.pi / 8), atol=1e-12)
    # Ends and beyond take the end poses; equal neighbours give that very pose.
    assert submaps.interpolate_pose(np.array([10.0, 12.0]), [a, b], 9.0) is not a
    np.testing.assert_array_equal(submaps.interpolate_pose(np.array([10.0, 12.0]), [a, b], 13), b)
    same = se2_matrix(0.1, 0.2, 0.3)
    np.testing.assert_array_equal(
        submaps.interpolate_pose(np.array([0.0, 1.0]), [same, same.copy()], 0.37), same)
    # The shorter arc: from +170 to -170 degrees passes through 180, not 0.
    q = slerp(matrix_to_quaternion(se2_matrix(0, 0, math.radians(170))[:3, :3]),
                      matrix_to_quaternion(se2_matrix(0, 0, math.radians(-170))[:3, :3]), 0.5)
    assert abs(abs(q[2]) - 1.0) < 1e-9  # a rotation by 180 degrees about z


def test_displacement_is_the_farthest_corner():
    # A 10 degree turn about the origin moves the corner (4, 3) of the box by 5 * 2 sin(5 deg).
    turn = se2_matrix(0.0, 0.0, math.radians(10))
    gap = submaps.displacement_m(turn, np.eye(4), (0.0, 0.0, 4.0, 3.0))
    assert gap == pytest.approx(5.0 * 2 * math.sin(math.radians(5)))
    assert submaps.displacement_m(se2_matrix(0.3, -0.4, 0), np.eye(4), (5, 5, 6, 6)) == \
        pytest.approx(0.5)


def _track(config: SubmapConfig | None = None) -> submaps.Track:
    fleet = FleetMap(small_config(), DIM)
    return submaps.Track(fleet.layer_ops, config or SubmapConfig(span_s=1.0, span_m=100.0),
                         np.eye(4))


def test_submaps_start_every_span_and_every_span_of_travel():
    track = _track(SubmapConfig(span_s=2.0, span_m=1.0))
    pose = np.eye(4)
    for i in range(10):  # 0.3 m and 0.5 s apart: travel cuts first (at 1.2 m)
        pose[0, 3] = 0.3 * i
        track.note_frame(0.5 * i, pose)
    starts = [sm.start_s for sm in track.submaps]
    assert starts == [-math.inf, 2.0, 4.0]  # 4 frames of 0.3 m (>= 1 m) each time
    still = _track(SubmapConfig(span_s=2.0, span_m=1.0))
    for i in range(10):
        still.note_frame(0.5 * i, np.eye(4))
    assert [sm.start_s for sm in still.submaps] == [-math.inf, 2.0, 4.0]
    assert still.submaps[1].first_frame_s == 2.0 and still.submaps[1].anchor is not None


def test_newer_information_wins_and_evidence_outside_keeps_its_transform():
    config = small_config().replace(submaps={"span_s": 1.0, "span_m": 100.0})
    fleet = FleetMap(config, DIM)
    for stamp, depth, intrinsics, pose, emb, layout in _frames(12, config=config):
        fleet.integrate("r", stamp, depth, intrinsics, pose, emb, layout)  # 0 to 5.5 s
    track = fleet.rovers["r"].track
    a, b, c = (se2_matrix(x, 0.0, 0.0) for x in (1.0, 2.0, 3.0))
    track.correct(a, applies_from_s=2.5, stamp_s=10.0)
    assert [sm.start_s for sm in track.submaps] == [-math.inf, 1.0, 2.0, 2.5, 3.0, 4.0, 5.0]
    placed = [sm.map_T_odom[0, 3] for sm in track.submaps]
    assert placed == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]
    # An older correction (stamp 5) for a later span moves none of what the newer placed.
    track.correct(b, applies_from_s=4.0, stamp_s=5.0)
    assert [sm.map_T_odom[0, 3] for sm in track.submaps][-2:] == [1.0, 1.0]
    np.testing.assert_array_equal(track.current, a)
    # A newer one for everything moves everything.
    track.correct(c, applies_from_s=None, stamp_s=11.0)
    assert {sm.map_T_odom[0, 3] for sm in track.submaps} == {3.0}


def _fused_track(frames: int = 12, interpolate: bool = False) -> submaps.Track:
    """A rover's track over frames 0.5 s apart (0 to 5.5 s), a submap every second."""
    config = small_config().replace(submaps={"span_s": 1.0, "span_m": 100.0,
                                             "interpolate_corrections": interpolate})
    fleet = FleetMap(config, DIM)
    for stamp, depth, intrinsics, pose, emb, layout in _frames(frames, config=config):
        fleet.integrate("r", stamp, depth, intrinsics, pose, emb, layout)
    return fleet.rovers["r"].track


def test_between_two_map_T_odom_corrections_submaps_are_interpolated():
    # map <- odom A from 1 s and B from 5 s: a submap whose reference time (the middle of its
    # span) lies between takes the pose interpolated between A at 1 s and B at 5 s: [2, 3) at
    # 2.5 s is 3/8 of the way, x 1.5 m, yaw 15 degrees.
    held = _fused_track()  # the default: each holds from its time on
    a, b = np.eye(4), se2_matrix(4.0, 0.0, math.radians(40))
    held.correct(a, applies_from_s=1.0, stamp_s=1.0)
    held.correct(b, applies_from_s=5.0, stamp_s=5.0)
    assert [sm.map_T_odom[0, 3] for sm in held.submaps] == [0.0] * 5 + [4.0]
    track = _fused_track(interpolate=True)
    track.correct(a, applies_from_s=1.0, stamp_s=1.0)
    track.correct(b, applies_from_s=5.0, stamp_s=5.0)
    placed = {sm.start_s: sm.map_T_odom for sm in track.submaps}
    for start, x, yaw in ((1.0, 0.5, 5), (2.0, 1.5, 15), (3.0, 2.5, 25), (4.0, 3.5, 35)):
        np.testing.assert_allclose(placed[start], se2_matrix(x, 0.0, math.radians(yaw)),
                                   atol=1e-12, err_msg=str(start))
    np.testing.assert_array_equal(placed[5.0], b)  # from the later one's time on: its pose
    np.testing.assert_array_equal(placed[-math.inf], np.eye(4))  # the configuration: no time
    assert track.counts["interpolated"] == 4
    assert len(track.pieces) >= 5, "submaps placed apart are stored apart"
    # One from 3 s on, older (stamp 4.5) than B but newer than A, holds from 3 to 5 s: it
    # splits the corridor. [4, 5) at 4.5 s lies 3/4 of the way from it (x 7) to B (x 4), and
    # [2, 3) 3/4 of the way from A (x 0); B still holds from 5 s on.
    track.correct(se2_matrix(7.0, 7.0, 0.0), applies_from_s=3.0, stamp_s=4.5)
    placed = {sm.start_s: sm.map_T_odom for sm in track.submaps}
    assert (placed[4.0][0, 3], placed[2.0][0, 3]) == pytest.approx((4.75, 5.25))
    np.testing.assert_array_equal(placed[5.0], b)
    # A newer one (stamp 7) from 3 s on supersedes B (from 5 s) and brackets [1, 3) with A:
    # [2, 3) at 2.5 s lies 3/4 of the way from A at 1 s to C at 3 s; from 3 s on, C.
    c = se2_matrix(2.0, 2.0, math.radians(20))
    track.correct(c, applies_from_s=3.0, stamp_s=7.0)
    placed = {sm.start_s: sm.map_T_odom for sm in track.submaps}
    np.testing.assert_allclose(placed[2.0], se2_matrix(1.5, 1.5, math.radians(15)), atol=1e-12)
    for start in (3.0, 4.0, 5.0):
        np.testing.assert_array_equal(placed[start], c)
    # Newer information that placed a submap (a trajectory, stamp 20) wins over the corridor:
    # [3, 4) lies between C at 3 s and E at 4 s (stamp 9) but keeps the trajectory's pose.
    t = se2_matrix(9.0, 9.0, 0.0)
    track.correct_trajectory([3.0, 4.0], [t, t], stamp_s=20.0)
    track.correct(se2_matrix(3.0, 3.0, 0.0), applies_from_s=4.0, stamp_s=9.0)
    np.testing.assert_array_equal({sm.start_s: sm.map_T_odom for sm in track.submaps}[3.0], t)


def test_the_corridor_keeps_the_newest_corrections_only():
    # SLAM's map -> odom at 20 Hz: the corridor keeps the newest CORRIDOR_ENTRIES, in order.
    track = _fused_track(interpolate=True)
    for k in range(3 * submaps.CORRIDOR_ENTRIES):
        t = 0.05 * k
        track.correct(se2_matrix(0.001 * k, 0.0, 0.0), applies_from_s=t, stamp_s=t)
    times = [t for t, _, _ in track.corridor]
    assert len(times) == submaps.CORRIDOR_ENTRIES and times == sorted(times)
    assert times[-1] == pytest.approx(0.05 * (3 * submaps.CORRIDOR_ENTRIES - 1))


def test_a_pose_is_placed_by_the_transform_of_its_time():
    track = _fused_track()
    moved = se2_matrix(10.0, 0.0, math.pi / 2)
    track.correct(moved, applies_from_s=3.0, stamp_s=5.0)
    np.testing.assert_array_equal(track.map_T_odom_at(2.5), np.eye(4))
    np.testing.assert_array_equal(track.map_T_odom_at(3.0), moved)
    np.testing.assert_array_equal(track.map_T_odom_at(99.0), moved)
    np.testing.assert_array_equal(track.map_T_odom_at(-5.0), np.eye(4))
    # The track of poses: each point through its own time's placement, (x, y) -> (10 - y, x)
    # from 3 s on.
    tracks = Trajectories(min_step_m=0.01)
    for stamp, x in ((1.0, 1.0), (4.0, 2.0)):
        pose = np.eye(4)
        pose[0, 3] = x
        tracks.record("r", stamp, pose)
    placed = tracks.placed("r", track.map_T_odom_at, max_points=10)
    np.testing.assert_allclose(placed.points_m, [[1.0, 0.0], [10.0, 2.0]], atol=1e-12)
    assert (placed.x_m, placed.y_m) == pytest.approx((10.0, 2.0))


# ---------------------------------------------------------------------------------------------
# The acceptance tests of issue 15.


def test_with_no_correction_submaps_answer_exactly_as_one_layer():
    """Differential: a rover's submaps (a new one every second) with no correction, and with
    corrections that do not change its placement, score bit for bit as the single STM and LTM
    layer that fusion and promotion build without submaps."""
    # No retirement by misses: it is FleetMap's (across layers), not fuse_frame's nor promote's
    config = small_config().replace(
        promotion={"min_confidence": 0.3, "min_coherence": 0.2, "min_passes_by_bins": 1,
                   "retire_after_misses": None},
        submaps={"span_s": 1.0, "span_m": 0.5})
    frames = _frames(24, config=config)
    fleet = FleetMap(config, DIM)
    stm = CellLayer(DIM, config.fusion.resolution_m, config.fusion.chunk_cells, "float32")
    ltm = CellLayer(DIM, config.fusion.resolution_m, config.fusion.chunk_cells, "float32")
    from crossmaps.services.mapper.fleet import project
    for i, (stamp, depth, intrinsics, pose, emb, layout) in enumerate(frames):
        if i % 7 == 3:  # a correction that keeps the placement (SLAM re-sending it)
            fleet.correct("r", np.eye(4), applies_from_s=stamp, stamp_s=stamp)
        fleet.integrate("r", stamp, depth, intrinsics, pose, emb, layout)
        result = fuse_frame(stm, project(config, stamp, depth, intrinsics, pose, emb, layout),
                            config.fusion)
        promote(result, ltm, stamp, config)
    track = fleet.rovers["r"].track
    assert len(track.submaps) >= 10, "the test needs many submaps"
    assert len(track.pieces) == 1, "no correction told them apart"
    assert len(ltm) > 0, "the test must promote"
    rng = np.random.default_rng(1)
    queries = rng.normal(size=(5, DIM))
    for memory, layer in (("stm", stm), ("ltm", ltm)):
        placed = [scoring.PlacedLayer(layer, np.eye(4), memory == "stm")]
        for q in queries:
            expected = scoring.score_layers(placed, q, fleet.last_update_s, config)
            _scores_equal(fleet.scores(q, memory), expected)
        # A batch's products come from one matrix product (or, for questions asked before, from
        # the dot cache): compare a batch with a batch, on a fresh cache.
        fleet._score_caches[memory] = scoring.ScoringCache()
        together = scoring.score_layers_many(placed, queries, fleet.last_update_s, config)
        for mine, expected in zip(fleet.scores_many(queries, memory), together, strict=True):
            _scores_equal(mine, expected)


def test_a_correction_from_t_moves_only_evidence_stamped_from_t_on():
    config = small_config().replace(submaps={"span_s": 2.0, "span_m": 100.0})
    frames = _frames(16, seed=3, config=config)
    t = frames[8][0]
    moved = se2_matrix(3.0, -2.0, math.radians(25))
    fleet = FleetMap(config, DIM)
    before = FleetMap(config, DIM)  # what frames before t alone build, where they were
    after = FleetMap(config, DIM, default_map_T_odom=moved)  # and frames from t on, moved
    for stamp, depth, intrinsics, pose, emb, layout in frames:
        if stamp == t:
            fleet.correct("r", moved, applies_from_s=t, stamp_s=t)
        fleet.integrate("r", stamp, depth, intrinsics, pose, emb, layout)
        (before if stamp < t else after).integrate("r", stamp, depth, intrinsics, pose, emb,
                                                   layout)
    track = fleet.rovers["r"].track
    assert len(track.pieces) == 2 and track.counts["splits"] == 1
    assert np.array_equal(track.pieces[0].map_T_odom, np.eye(4))
    assert np.array_equal(track.pieces[1].map_T_odom, moved)
    # The STM of each piece is exactly what its own frames build (fresh accumulators after t),
    # placed by its own transform.
    for piece, reference in zip(track.pieces, (before, after), strict=True):
        mine, theirs = piece.layers["stm"].gather(), reference.rovers["r"].stm.gather()
        order_a, order_b = np.lexsort(mine["cells"].T), np.lexsort(theirs["cells"].T)
        for name in ("cells", "direction", "s_norm", "weight", "viewpoints", "last_seen_s"):
            np.testing.assert_array_equal(mine[name][order_a], theirs[name][order_b], name)
    # A late correction (frames from t already fused) moves the cells whose evidence comes
    # from t on, by their mean time, and leaves the older ones where they were.
    late = FleetMap(config, DIM)
    for stamp, depth, intrinsics, pose, emb, layout in frames:
        late.integrate("r", stamp, depth, intrinsics, pose, emb, layout)
    live = late.rovers["r"].stm.gather()
    late.correct("r", moved, applies_from_s=t, stamp_s=frames[-1][0])
    kept, gone = (late.rovers["r"].track.pieces[k].layers["stm"].gather() for k in (0, 1))
    assert np.all(kept["mean_seen_s"] < t) and np.all(gone["mean_seen_s"] >= t)
    assert len(kept["cells"]) + len(gone["cells"]) == len(live["cells"])


@pytest.fixture(scope="module")
def oracle():
    return LabelOracleEmbedder()


DRIFTING_SQUARE = """
name = "drifting-square"
seed = 5
[world]
size_m = [7.0, 7.0]
[camera]
width = 96
height = 72
fps = 4.0
[rover]
waypoints_m = [[1.2, 1.2], [5.8, 1.2], [5.8, 5.8], [1.2, 5.8]]
speed_mps = 0.8
laps = 1.6
[drift]
yaw_deg_per_m = 1.5
xy_per_m = 0.02
[loop_closure]
every_s = 8.0
publish = "trajectory"
[[objects]]
class = "sofa"
center_m = [3.5, 3.5]
size_m = [1.4, 0.8, 0.8]
[[objects]]
class = "bookshelf"
center_m = [3.5, 6.75]
size_m = [1.5, 0.35, 1.8]
[[objects]]
class = "plant"
center_m = [6.6, 3.0]
size_m = [0.5, 0.5, 1.2]
shape = "cylinder"
"""


def _drive_square(oracle, corrected: bool, unplaced: bool = False):
    world = SimWorld(scenario_from_toml(DRIFTING_SQUARE))
    config = small_config().replace(fusion={"resolution_m": 0.1, "chunk_cells": 32})
    config = config.replace(tiling={"coarse": config.tiling.coarse, "fine": config.tiling.fine})
    fleet = FleetMap(config, oracle.dim, default_map_T_odom=None if unplaced else np.eye(4))
    layout = TileLayout.from_config(config.tiling, world.intrinsics.width,
                                    world.intrinsics.height)
    for frame in world:
        if corrected and frame.trajectory is not None:
            fleet.correct_trajectory("r", [s for s, _ in frame.trajectory],
                                     [p for _, p in frame.trajectory], frame.stamp_s)
        tiles = oracle.embed_tiles([FrameForEncoding(frame.rgb, frame.class_image,
                                                     frame.class_names, frame.stamp_s)], layout)
        fleet.integrate("r", frame.stamp_s, frame.depth_m, frame.intrinsics,
                        frame.odom_T_camera, tiles[0], layout)
    return world, fleet


def _landmark_errors(world, fleet, oracle, memory="stm"):
    names = world.class_names
    vectors = oracle.embed_text([f"a {name}" for name in names])
    scores = [fleet.scores(v, memory) for v in vectors]
    best = np.argmax(np.stack([s.cosine for s in scores]), axis=0)
    errors = {}
    for name in ("sofa", "bookshelf", "plant"):
        truth = world.class_footprint(name, 1e9, 0.1)
        errors[name] = landmark_error_m(scores[0].cells[best == names.index(name)], truth, 0.1)
    return errors


def test_a_trajectory_correction_bends_a_drifted_square_back_onto_its_truth(oracle):
    world, drifted = _drive_square(oracle, corrected=False)
    _, bent = _drive_square(oracle, corrected=True)
    track = bent.rovers["r"].track
    assert track.counts["trajectory"] >= 3 and track.counts["submaps_reanchored"] > 5
    before = _landmark_errors(world, drifted, oracle)
    after = _landmark_errors(world, bent, oracle)
    # Drift puts the second lap's evidence a metre or more off; corrected, it lies on (or
    # within a cell or two of) the objects.
    assert np.mean(list(before.values())) > 0.5, before
    assert max(after.values()) < 0.25, after
    assert all(after[k] < before[k] for k in after), (before, after)
    # Each submap a trajectory spanned is placed where the truth puts the odom frame at its
    # reference time (those after the last closure keep the last transform known).
    subs = track.submaps
    covered = [i for i, sm in enumerate(subs[:-1]) if math.isfinite(sm.placed_s)
               and track._reference_s(subs, i) <= sm.placed_s]
    assert len(covered) > 5
    for i in covered:
        truth = world.map_T_odom_true(round(track._reference_s(subs, i) * 4.0))
        assert np.linalg.norm(subs[i].map_T_odom[:2, 3] - truth[:2, 3]) < 0.02


def test_an_unplaced_rover_answers_nothing_until_a_correction_places_it(oracle):
    world, fleet = _drive_square(oracle, corrected=False, unplaced=True)
    rover = fleet.rovers["r"]
    assert not rover.placed and fleet.cell_counts()["stm"] > 1000, "kept, not placed"
    query = oracle.embed_text(["a sofa"])[0]
    assert len(fleet.scores(query, "stm")) == 0 and fleet.query(query, "stm").targets == []
    assert fleet.placed_layers("stm") == []
    fleet.correct("r", world.initial_map_T_odom, applies_from_s=30.0, stamp_s=30.0)
    assert rover.placed, "the first correction places all of its evidence"
    assert all(sm.map_T_odom is not None for sm in rover.track.submaps)
    assert len(fleet.scores(query, "stm")) == fleet.cell_counts()["stm"]
    top = fleet.query(query, "stm", top_k=1).targets[0]
    sofa = next(o for o in world.objects_at(0.0) if o.class_name == "sofa")
    assert math.dist((top.x_m, top.y_m), sofa.centre_m) < 1.0


def test_settling_merges_pieces_into_the_map_frame_exactly():
    config = small_config().replace(fusion={"embedding_dtype": "float32"},
                                    submaps={"span_s": 1.0, "span_m": 100.0, "settle_s": 1e9})
    frames = _frames(12, seed=5, config=config)
    fleet = FleetMap(config, DIM)
    for k, (stamp, depth, intrinsics, pose, emb, layout) in enumerate(frames):
        if k in (4, 8):
            fleet.correct("r", se2_matrix(0.3 * k, 0.1, math.radians(7 * k)), stamp, stamp)
        fleet.integrate("r", stamp, depth, intrinsics, pose, emb, layout)
    track = fleet.rovers["r"].track
    assert len(track.pieces) == 3
    q = np.random.default_rng(2).normal(size=DIM)
    composed = {m: fleet.scores(q, m) for m in ("stm", "ltm")}
    track.config = SubmapConfig(span_s=1.0, span_m=100.0, settle_s=0.5)
    assert track.settle(frames[-1][0] + 1.0) == 2 and len(track.pieces) == 1
    for memory in ("stm", "ltm"):
        merged = fleet.scores(q, memory)
        a, b = composed[memory], merged
        order_a, order_b = np.lexsort(a.cells.T[::-1]), np.lexsort(b.cells.T[::-1])
        np.testing.assert_array_equal(a.cells[order_a], b.cells[order_b])
        for field in ("cosine", "coherence", "confidence"):
            np.testing.assert_allclose(getattr(a, field)[order_a], getattr(b, field)[order_b],
                                       rtol=1e-4, atol=1e-5, err_msg=f"{memory} {field}")


def test_merge_layer_adds_decayed_accumulators():
    # Two one-cell layers at 0 s and 30 s (one half-life apart), placed in the same map cell:
    # S = 0.5 * 2 e1 + 1 e2, W = 0.5 * 4 + 1, counts add, masks OR, mean time by weight.
    config = small_config()
    fusion = config.fusion
    into = CellLayer(2, fusion.resolution_m, fusion.chunk_cells, "float32")
    for stamp, vector, weight, view in ((0.0, [2.0, 0.0], 4.0, 1), (30.0, [0.0, 1.0], 1.0, 2)):
        layer = CellLayer(2, fusion.resolution_m, fusion.chunk_cells, "float32")
        unit = (np.array([vector]) / np.linalg.norm(vector)).astype(np.float32)
        frame = ProjectedFrame(stamp, np.array([[0, 0]]), np.zeros(1, np.int64),
                               np.array([1.0]), unit, np.array([1.0, 0.0]))
        fuse_frame(layer, frame, fusion)
        chunk = next(iter(layer))
        chunk.s_norm[0], chunk.weight[0], chunk.coherence_weight[0] = np.linalg.norm(vector), \
            weight, weight
        chunk.viewpoints[0] = view
        merge_layer(into, layer, np.eye(4), True, fusion)
    cell = into.gather()
    s = cell["direction"][0] * cell["s_norm"][0]
    np.testing.assert_allclose(s, [1.0, 1.0], rtol=1e-6)
    assert cell["weight"][0] == pytest.approx(3.0)
    assert cell["count"][0] == 2 and cell["viewpoints"][0] == 3
    assert cell["last_seen_s"][0] == 30.0 and cell["first_seen_s"][0] == 0.0
    assert cell["mean_seen_s"][0] == pytest.approx((2.0 * 0.0 + 1.0 * 30.0) / 3.0)


@pytest.mark.parametrize("tops_m,merged_m", [((1.5,), 1.5), ((1.5, 0.25), 1.5),
                                             ((0.25, 1.5), 1.5)])
def test_merge_layer_keeps_the_highest_top(tops_m, merged_m):
    # A settled cell stands as high as the highest evidence merged into it, a cell new to the
    # settled layer as high as its own (it came out 0 before: seeing through never judged it).
    fusion = small_config().fusion
    into = CellLayer(2, fusion.resolution_m, fusion.chunk_cells, "float32")
    for stamp, top_m in enumerate(tops_m):
        layer = CellLayer(2, fusion.resolution_m, fusion.chunk_cells, "float32")
        frame = ProjectedFrame(float(stamp), np.array([[0, 0]]), np.zeros(1, np.int64),
                               np.array([1.0]), np.array([[1.0, 0.0]], np.float32),
                               np.array([1.0, 0.0]), height_m=np.array([top_m], np.float32))
        fuse_frame(layer, frame, fusion)
        merge_layer(into, layer, np.eye(4), True, fusion)
    assert float(into.gather()["top_m"][0]) == pytest.approx(merged_m, abs=1e-3)
