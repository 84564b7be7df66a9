"""A map split across mapper shards answers as the one map (in process; the processes and
Zenoh are in tests/test_shards_stack.py): each shard fuses the points in its regions, the two
phases of a question are merged by the query service's own code."""

from __future__ import annotations

import time

import numpy as np
import pytest

from crossmaps.bench.shards import map_chunks
from crossmaps.services.encoder.embedder import FrameForEncoding
from crossmaps.services.encoder.oracle import LabelOracleEmbedder
from crossmaps.services.mapper import scoring
from crossmaps.services.mapper.fleet import FleetMap, project
from crossmaps.services.mapper.sharding import MapperShard, best_candidates, rerank
from crossmaps.services.query.fanout import ShardFanOut
from crossmaps.shared import wire
from crossmaps.shared.shards import (
    ShardConfig,
    merge_targets,
    merged_background,
    stitch,
)
from crossmaps.shared.sim.scenario import scenario_from_toml
from crossmaps.shared.sim.world import SimWorld
from crossmaps.shared.tiles import TileLayout
from tests.helpers import small_config
from tests.test_submaps import DRIFTING_SQUARE

SHARDS = ("a", "b", "c")


class InProcessFanOut(ShardFanOut):
    """The query service's fan-out with the shards called directly instead of over Zenoh."""

    def __init__(self, shards: dict[str, tuple[MapperShard, FleetMap]], config: ShardConfig,
                 chunk_cells: int, resolution_m: float, down: frozenset[str] = frozenset()):
        super().__init__(wire.Keys(), config, chunk_cells, resolution_m)
        self.shards = shards
        self.down = down

    def _gather(self, session, request, kind, expected, deadline):
        request = wire.decode(wire.encode(request), wire.ShardScoreRequest)
        got = {}
        for shard_id, (shard, fleet) in self.shards.items():
            if shard_id in self.down or shard_id not in expected:
                continue
            reply = (shard.background(fleet, request) if request.phase == "background"
                     else shard.directions(fleet, request) if request.phase == "directions"
                     else shard.answer(fleet, request))
            got[shard_id] = wire.decode(wire.encode(reply), kind)
        return got, []


@pytest.fixture(scope="module")
def maps():
    """The drifting square's first 90 frames (placed at the identity: no corrections, so no
    cell crosses a border) into one map and into three shards of regions of one 8-cell chunk
    (0.8 m: the objects straddle many borders)."""
    oracle = LabelOracleEmbedder()
    world = SimWorld(scenario_from_toml(DRIFTING_SQUARE))
    config = small_config().replace(fusion={"resolution_m": 0.1, "chunk_cells": 8})
    shard_config = ShardConfig(shard_ids=SHARDS, region_chunks=1)
    layout = TileLayout.from_config(config.tiling, world.intrinsics.width,
                                    world.intrinsics.height)
    one = FleetMap(config, oracle.dim)
    shards = {s: (MapperShard(s, shard_config, config), FleetMap(config, oracle.dim))
              for s in SHARDS}
    solo = (MapperShard("solo", ShardConfig(shard_ids=("solo",)), config),
            FleetMap(config, oracle.dim))
    for i, frame in enumerate(world):
        if i >= 90:
            break
        tiles = oracle.embed_tiles([FrameForEncoding(frame.rgb, frame.class_image,
                                                     frame.class_names, frame.stamp_s)], layout)
        projected = project(config, frame.stamp_s, frame.depth_m, frame.intrinsics,
                            frame.odom_T_camera, tiles[0], layout)
        one.integrate_projected("r", projected, frame.odom_T_camera)
        for shard, fleet in (*shards.values(), solo):
            fleet.integrate_projected("r", projected, frame.odom_T_camera, shard.select)
    texts = list(oracle.embed_text(["a sofa", "a bookshelf", "a plant", "the floor"]))
    return one, shards, shard_config, config, texts, solo


def test_shards_hold_the_one_maps_cells_between_them(maps):
    one, shards, _, _, _, _ = maps
    for memory in ("stm", "ltm"):
        whole = one.cell_counts()[memory]
        parts = [fleet.cell_counts()[memory] for _, fleet in shards.values()]
        assert whole > 0 and sum(parts) == whole, (memory, whole, parts)
        assert memory == "ltm" or all(p > 0 for p in parts), parts
    kept = sum(s.points_kept for s, _ in shards.values())
    left = sum(s.points_left for s, _ in shards.values())
    assert left == 2 * kept  # every point is kept by exactly one shard of three


@pytest.mark.parametrize("memory", ["stm", "ltm", "fused"])
def test_sharded_answers_equal_the_one_maps(maps, memory):
    one, shards, shard_config, config, texts, _ = maps
    fanout = InProcessFanOut(shards, shard_config, config.fusion.chunk_cells,
                             config.fusion.resolution_m)
    answered = 0
    for text in texts:
        for top_k, region in ((5, None), (3, (1.0, 1.0, 4.0, 4.5))):
            expected = one.query(text, memory, top_k, region)
            request = wire.TextQueryRequest(text="x", memory=memory, top_k=top_k,
                                            region_m=region, include_heatmap=True)
            answer = fanout.ask(None, text, request, 5.0)
            assert not answer.partial and answer.background_exact
            got = [(t.x_m, t.y_m, t.score, t.confidence) for t in answer.reply.targets]
            want = [(t.x_m, t.y_m, t.score, t.confidence) for t in expected.targets]
            assert got == want, (memory, top_k, region)
            answered += bool(want)
            assert answer.reply.cells_scored == len(expected.scores)
            if len(expected.scores) == 0:
                assert answer.reply.heatmap is None
                continue
            raster = scoring.heatmap(expected.scores)
            assert answer.reply.heatmap.origin_m == raster.origin_m
            np.testing.assert_array_equal(answer.reply.heatmap.array(), raster.values)
    assert answered >= 4


@pytest.mark.parametrize("memory", ["stm", "ltm", "fused"])
def test_sharded_targets_take_the_one_maps_calibrated_probability(maps, memory):
    """The third phase: each shard sends the directions of the merged targets in its regions;
    they are, bit for bit, the one mapper's for its targets (`node.target_directions`), so the
    query service gives them the same three-feature probability (its own `contrasted`)."""
    from types import SimpleNamespace

    from crossmaps.services.mapper.node import target_directions
    from crossmaps.services.query.node import QueryService
    from crossmaps.shared.calibration import load_calibration
    from crossmaps.shared.negatives import NEGATIVE_PHRASES

    one, shards, shard_config, config, texts, _ = maps
    assert load_calibration().uses_agreement  # the shipped calibration takes the agreement
    phrases = np.asarray(LabelOracleEmbedder().embed_text(list(NEGATIVE_PHRASES)), np.float32)
    service = SimpleNamespace(phrases=lambda: phrases)
    fanout = InProcessFanOut(shards, shard_config, config.fusion.chunk_cells,
                             config.fusion.resolution_m)
    compared = moved = 0
    for text in texts:
        request = wire.TextQueryRequest(text="x", memory=memory, top_k=5)
        answer = fanout.ask(None, text, request, 5.0)
        score = wire.ScoreRequest.build(text, memory=memory, top_k=5)
        expected = one.query(text, memory, 5, None)
        targets = tuple(wire.Target(x_m=t.x_m, y_m=t.y_m, score=t.score,
                                    confidence=t.confidence, memory=t.memory,
                                    probability=t.probability) for t in expected.targets)
        want = wire.ScoreReply(memory=memory, targets=targets, heatmap=None,
                               cells_scored=len(expected.scores), map_stamp_s=None,
                               found=False,
                               directions=target_directions(one, expected.targets, score))
        if not want.targets:
            assert answer.reply.directions is None
            continue
        assert answer.reply.directions == want.directions  # bit for bit
        got = QueryService.contrasted(service, answer.reply, text)
        wanted = QueryService.contrasted(service, want, text)
        assert [t.probability for t in got.targets] == [t.probability for t in wanted.targets]
        assert got.found == wanted.found
        # Not the two-feature fallback: the agreement moves the probabilities.
        moved += [t.probability for t in got.targets] != [t.probability for t in
                                                           answer.reply.targets]
        compared += 1
    assert compared >= 2 and moved >= 1 and fanout.directions_short == 0


def test_a_shard_that_is_down_makes_the_answer_partial_and_names_its_regions(maps):
    one, shards, shard_config, config, texts, _ = maps
    fanout = InProcessFanOut(shards, shard_config, config.fusion.chunk_cells,
                             config.fusion.resolution_m, down=frozenset({"b"}))
    request = wire.TextQueryRequest(text="x", memory="stm", top_k=5, include_heatmap=True)
    started = time.monotonic()
    answer = fanout.ask(None, texts[0], request, 5.0)
    assert time.monotonic() - started < 5.0
    assert answer.partial and answer.missing_shards == ("b",)
    assert answer.shards_answered == ("a", "c")
    assert answer.missing_regions
    assert all(fanout.ownership.owner(r) == "b" for r in answer.missing_regions)
    # The regions of b that hold cells of the one map are all named.
    cells = one.scores(texts[0], "stm").cells
    regions_b = {tuple(r) for r in fanout.ownership.regions_of(cells)
                 if fanout.ownership.owner(tuple(r)) == "b"}
    assert regions_b <= set(answer.missing_regions)
    b_cells = shards["b"][1].cell_counts()["stm"]
    assert answer.reply.cells_scored == len(cells) - b_cells


def test_one_shard_is_the_one_map_bit_for_bit(maps):
    one, _, _, _, texts, (shard, fleet) = maps
    assert shard.points_left == 0 and shard.points_kept > 0
    for memory in ("stm", "ltm", "fused"):
        for text in texts:
            a, b = one.scores(text, memory), fleet.scores(text, memory)
            for name in ("cells", "cosine", "coherence", "confidence", "heat", "rank"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name), name)


def test_rerank_is_the_passes_own_arithmetic(maps):
    one, _, _, _, texts, _ = maps
    scores = one.scores(texts[0], "stm")
    quantile = one.config.query.target_contrast_quantile
    k = min(len(scores) - 1, int(quantile * len(scores)))
    background = float(np.partition(scores.cosine, k)[k])
    np.testing.assert_array_equal(rerank(scores, background).rank, scores.rank)
    value, exact = merged_background([scores.cosine[:100], scores.cosine[100:]],
                                     [100, len(scores) - 100], quantile, None)
    assert (value, exact) == (background, True)
    _, inexact = merged_background([scores.cosine[::2]], [len(scores)], quantile, None)
    assert not inexact


def test_merge_targets_by_hand() -> None:
    # Four cells of 1 m: (0,0) rank 4, (0,1) rank 3 lies within 1.5 m of it, (5,0) rank 2,
    # (9,9) rank 0 is never a target.
    cells = np.array([[0, 1], [5, 0], [0, 0], [9, 9]])
    rank = np.array([3, 2, 4, 0], np.float32)
    heat = np.array([0.3, 0.2, 0.4, 0.9], np.float32)
    conf = np.array([0.5, 0.6, 0.7, 0.8], np.float32)
    out = merge_targets(cells, rank, heat, conf, 5, 1.5, 1.0)
    assert [(t.x_m, t.y_m, t.score) for t in out] == [(0.5, 0.5, pytest.approx(0.4)),
                                                     (5.5, 0.5, pytest.approx(0.2))]
    assert [t.x_m for t in merge_targets(cells, rank, heat, conf, 5, 0.5, 1.0)] == [
        0.5, 0.5, 5.5]


def test_best_candidates_keep_ties_and_drop_ranks_of_zero() -> None:
    rank = np.array([0.0, 0.5, 0.5, 0.9, 0.1], np.float32)
    cells = np.array([[0, 0], [3, 0], [1, 0], [2, 0], [4, 0]])
    scores = scoring.CellScores(cells=cells, cosine=rank, coherence=rank, confidence=rank,
                                heat=rank, rank=rank, resolution_m=0.1)
    # best first, the tie of 0.5 by cell: (1, 0) before (3, 0); count cuts after the order.
    assert best_candidates(scores, 2).tolist() == [3, 2]
    assert best_candidates(scores, 9).tolist() == [3, 2, 1, 4]


def test_stitch_places_rasters_by_whole_cells() -> None:
    a = np.array([[1.0, np.nan]], np.float32)  # cells (2, 3), (3, 3) at 0.5 m
    b = np.array([[np.nan], [7.0]], np.float32)  # cells (3, 2), (3, 3)... (3, 3) empty in a
    origin, values = stitch([((1.0, 1.5), 0.5, a), ((1.5, 1.0), 0.5, b)])
    assert origin == (1.0, 1.0)
    np.testing.assert_array_equal(values, np.array([[np.nan, np.nan], [1.0, 7.0]],
                                                   np.float32))


def _update(seq: int, stamp: float, rover: str = "r") -> wire.MapUpdate:
    return wire.MapUpdate(rover_id=rover, seq=seq, stamp_s=stamp, cells_updated=0,
                          cells_stm=0, cells_ltm=0, fused_wall_s=1.0)


def test_missed_frames_are_judged_once_a_newer_frame_is_fused() -> None:
    """Restored up to 10 s. The others fused 10 (the file holds it), 10.5, 11 (reported twice,
    by two mappers), 11.5 and 12; this shard fuses 10.5 and, the history no longer holding
    11, goes on at 11.5: 11 is missed, once; 12 is not judged until a newer frame is fused
    here, then it is not missed since this shard fused it."""
    from crossmaps.services.mapper.sharding import MissedFrames

    missed = MissedFrames({"r": 10.0})
    assert missed.holds("r", 10.0) and not missed.holds("r", 10.5)
    assert not missed.holds("q", -1e9)  # a rover the file never saw
    for u in (_update(20, 10.0), _update(21, 10.5), _update(22, 11.0), _update(22, 11.0)):
        missed.seen(u)
    assert missed.count() == 0  # nothing fused here yet: 10.5 and 11 may still come
    missed.fused("r", 10.5)
    assert missed.count() == 0
    missed.fused("r", 11.5)
    assert missed.count() == 1  # 11 is older than a frame fused here
    missed.seen(_update(23, 11.5))  # the others' update of a frame fused here
    missed.seen(_update(22, 11.0))  # a third mapper's late update of the missed one
    missed.seen(_update(24, 12.0))
    missed.seen(_update(5, 3.0, rover="q"))  # a rover new to this shard
    assert missed.count() == 1
    missed.fused("r", 12.0)
    missed.fused("r", 12.5)
    missed.seen(_update(25, 12.2))  # older than 12.5, never fused here: missed at once
    assert missed.count() == 2
    missed.fused("q", 3.5)
    assert missed.count() == 3  # q's 3.0 came before its first frame here


def _layers(fleet: FleetMap) -> dict[tuple, dict[str, np.ndarray]]:
    """Every chunk's arrays, with its cells, by (rover, piece, memory, chunk key)."""
    return {key: {**chunk.arrays(), "cells": chunk.cells()} for key, chunk in map_chunks(fleet)}


def assert_same_map(a: FleetMap, b: FleetMap) -> None:
    """Bit for bit: the same chunks, cells, slots and values; the same rover records."""
    left, right = _layers(a), _layers(b)
    assert left.keys() == right.keys()
    for key, arrays in left.items():
        assert arrays.keys() == right[key].keys(), key
        for name, values in arrays.items():
            np.testing.assert_array_equal(values, right[key][name], f"{key} {name}")
            assert values.dtype == right[key][name].dtype
    assert {r: (s.frames_fused, s.last_stamp_s) for r, s in a.rovers.items()} == \
        {r: (s.frames_fused, s.last_stamp_s) for r, s in b.rovers.items()}


def drifting_square(count: int):
    """The drifting square's first `count` frames, projected (regions of one 8-cell chunk's
    config): (config, dim, [(stamp_s, projected, odom_T_camera, trajectory or None)]), each
    loop closure's trajectory correction with the frame it comes with."""
    oracle = LabelOracleEmbedder()
    world = SimWorld(scenario_from_toml(DRIFTING_SQUARE))
    config = small_config().replace(fusion={"resolution_m": 0.1, "chunk_cells": 8})
    layout = TileLayout.from_config(config.tiling, world.intrinsics.width,
                                    world.intrinsics.height)
    frames = []
    for i, frame in enumerate(world):
        if i >= count:
            break
        tiles = oracle.embed_tiles([FrameForEncoding(frame.rgb, frame.class_image,
                                                     frame.class_names, frame.stamp_s)], layout)
        frames.append((frame.stamp_s, project(config, frame.stamp_s, frame.depth_m,
                                              frame.intrinsics, frame.odom_T_camera, tiles[0],
                                              layout), frame.odom_T_camera, frame.trajectory))
    return config, oracle.dim, frames


@pytest.fixture(scope="module")
def stream():
    """The drifting square's first 80 frames, projected, for shard b of three (regions of one
    8-cell chunk), placed at the identity (its loop closures left out)."""
    config, dim, frames = drifting_square(80)
    return config, dim, [f[:3] for f in frames], MapperShard(
        "b", ShardConfig(shard_ids=SHARDS, region_chunks=1), config)


@pytest.mark.parametrize("history_from", [30, 45])
def test_a_restarted_shard_replays_its_history_into_the_map_that_never_died(
        stream, tmp_path, history_from):
    """Shard b commits after frame 40 and dies after frame 50 (41-50 were fused, not
    committed); restarted from its file, it is given the publishers' histories from frame
    `history_from` on (30: from before the file's stamp, the frames the file holds skipped;
    45: the history no longer holds 41-44) and the live frames after them, and the others'
    updates of every frame. With the whole history its map is, bit for bit, the map of a
    shard that never died, and nothing is counted missed; with the short one, the four frames
    are counted missed, and the map is the one that never had them."""
    from crossmaps.services.mapper.sharding import MissedFrames
    from crossmaps.services.mapper.store import MapStore, read_rover_stamps, snapshot_dirty

    config, dim, frames, shard = stream
    never_died, died = FleetMap(config, dim), FleetMap(config, dim)
    path = tmp_path / "b.sqlite"
    for i, (_, projected, pose) in enumerate(frames):
        never_died.integrate_projected("r", projected, pose, shard.select)
        if i <= 50:
            died.integrate_projected("r", projected, pose, shard.select)
        if i == 40:
            with MapStore(path, config, dim, "oracle") as store:
                store.commit(*snapshot_dirty(died))
    assert read_rover_stamps(tmp_path / "none.sqlite") == {}
    assert read_rover_stamps(path) == {"r": frames[40][0]}  # what a shard reads first
    restarted = FleetMap(config, dim)
    with MapStore(path, config, dim, "oracle") as store:
        store.load_into(restarted)
    assert restarted.rovers["r"].last_stamp_s == frames[40][0]
    missed = MissedFrames({"r": restarted.rovers["r"].last_stamp_s})
    held = 0
    for i, (stamp, projected, pose) in enumerate(frames):
        missed.seen(_update(i, stamp))  # the others fuse every frame (in the order it comes)
        if i < history_from:
            continue  # the history begins here
        if missed.holds("r", stamp):
            held += 1
            continue
        restarted.integrate_projected("r", projected, pose, shard.select)
        missed.fused("r", stamp)
    lost = range(41, history_from)
    assert held == max(0, 41 - history_from)
    assert missed.count() == len(lost)
    if not lost:
        assert_same_map(restarted, never_died)
        return
    without = FleetMap(config, dim)  # the map of a shard that never had the lost frames
    for i, (_, projected, pose) in enumerate(frames):
        if i not in lost:
            without.integrate_projected("r", projected, pose, shard.select)
    assert_same_map(restarted, without)


def _owned_cells(fleet: FleetMap, ownership, shard: str, memory: str) -> set[tuple[int, int]]:
    """The map cells of a fleet's placed layers that lie in `shard`'s regions."""
    out = set()
    for rover in fleet.rovers.values():
        for layer, pose in rover.layers(memory):
            for chunk in layer:
                cells = scoring.place_cells(chunk.cells(), fleet.config.fusion.resolution_m,
                                            pose)
                out |= {tuple(c) for c in cells[ownership.mask(cells, shard)].tolist()}
    return out


def test_a_gone_shards_regions_are_taken_and_given_back(stream, tmp_path):
    """Shards a, b, c of three; c commits after frame 39 and its token goes (t = 1 s). a and b
    take its regions at once: frames 40-59 fall to them there, and the answer names c gone and
    its regions taken, with no partial part; what the takers hold there is exactly what a map
    fed only frames 40-59 holds there. c comes back (t = 3 s) restored from its file with the
    histories' frames 40-69 (the file's skipped); until its token has held for 2 s (t = 5 s)
    the query service still asks a and b, c's reply is not awaited and its regions stay
    flagged. From t = 5 s a and b drop what they took (their own regions untouched: each is
    bit for bit the shard that never saw c go) and the merged answers are the one map's."""
    from crossmaps.services.mapper.store import MapStore, snapshot_dirty
    from crossmaps.shared.shards import Membership, Ownership

    config, dim, frames, _ = stream
    shard_config = ShardConfig(shard_ids=SHARDS, region_chunks=1)
    clock = [0.0]

    def membership(own: str | None) -> Membership:
        members = Membership(SHARDS, 2.0, own=own, clock=lambda: clock[0])
        for shard in SHARDS:
            members.present(shard)
        return members

    members = {s: membership(s) for s in SHARDS}
    shards = {s: (MapperShard(s, shard_config, config, members[s]), FleetMap(config, dim))
              for s in SHARDS}
    never = {s: (MapperShard(s, shard_config, config), FleetMap(config, dim)) for s in "ab"}
    one, since = FleetMap(config, dim), FleetMap(config, dim)
    query_members = membership(None)
    fanout = InProcessFanOut(shards, shard_config, config.fusion.chunk_cells,
                             config.fusion.resolution_m)
    fanout.membership = query_members
    path = tmp_path / "c.sqlite"
    home = Ownership.from_config(shard_config, config.fusion.chunk_cells)

    def fuse(i: int, who: tuple[str, ...]) -> None:
        _, projected, pose = frames[i]
        for shard_id in who:
            shard, fleet = shards[shard_id]
            shard.follow(fleet)
            fleet.integrate_projected("r", projected, pose, shard.select)

    def ask(memory: str = "stm"):
        request = wire.TextQueryRequest(text="x", memory=memory, top_k=5,
                                        include_heatmap=True)
        return fanout.ask(None, texts[0], request, 5.0)

    oracle = LabelOracleEmbedder()
    texts = list(oracle.embed_text(["a sofa", "a bookshelf", "a plant"]))
    for i, (_, projected, pose) in enumerate(frames):
        one.integrate_projected("r", projected, pose)
        for shard, fleet in never.values():
            fleet.integrate_projected("r", projected, pose, shard.select)
        if 40 <= i < 60:
            since.integrate_projected("r", projected, pose)
    for i in range(40):
        fuse(i, SHARDS)
    with MapStore(path, config, dim, "oracle") as store:
        store.commit(*snapshot_dirty(shards["c"][1]))
    clock[0] = 1.0
    for m in (members["a"], members["b"], query_members):
        m.gone("c")
    fanout.down = frozenset({"c"})
    for i in range(40, 60):
        fuse(i, ("a", "b"))
    taken = ask()
    assert not taken.partial and taken.gone_shards == ("c",)
    assert taken.taken_regions and all(home.owner(r) == "c" for r in taken.taken_regions)
    assert taken.shards_answered == ("a", "b")
    held = set().union(*(_owned_cells(shards[s][1], home, "c", "stm") for s in "ab"))
    assert held and held == _owned_cells(since, home, "c", "stm")
    # c restarts: its file (frames 0-39), then the histories' 40-69, while a and b go on.
    restarted = FleetMap(config, dim)
    with MapStore(path, config, dim, "oracle") as store:
        store.load_into(restarted)
    shards["c"] = (MapperShard("c", shard_config, config, membership("c")), restarted)
    fanout.shards = shards
    fanout.down = frozenset()
    clock[0] = 3.0
    for m in (members["a"], members["b"], query_members):
        m.present("c")  # back: counts from t = 5 s
    for i in range(60, 70):
        fuse(i, ("a", "b"))
    b_file = MapStore(tmp_path / "b.sqlite", config, dim, "oracle")
    b_file.commit(*snapshot_dirty(shards["b"][1]))  # b's file holds what it took
    for i in range(40, 70):
        fuse(i, ("c",))
    held = ask()
    assert held.gone_shards == ("c",) and held.shards_answered == ("a", "b")
    assert all(shards[s][0].taken_cells_dropped == 0 for s in "ab")
    clock[0] = 5.0
    for i in range(70, 80):
        fuse(i, SHARDS)
    for shard_id in "ab":
        shard, fleet = shards[shard_id]
        assert shard.taken_cells_dropped > 0
        assert_same_map(fleet, never[shard_id][1])  # what it took is gone, its own intact
    for memory in ("stm", "ltm", "fused"):
        for text in texts:
            request = wire.TextQueryRequest(text="x", memory=memory, top_k=5,
                                            include_heatmap=True)
            answer = fanout.ask(None, text, request, 5.0)
            assert not answer.partial and not answer.gone_shards and not answer.taken_regions
            expected = one.query(text, memory, 5, None)
            assert [(t.x_m, t.y_m, t.score, t.confidence) for t in answer.reply.targets] == \
                [(t.x_m, t.y_m, t.score, t.confidence) for t in expected.targets], memory
            assert answer.reply.cells_scored == len(expected.scores)
    assert fanout.candidates_not_theirs == 0
    # b's file loses what b dropped at its next commit: it loads as the b that never took.
    with b_file:
        b_file.commit(*snapshot_dirty(shards["b"][1]))
    reloaded = FleetMap(config, dim)
    with MapStore(tmp_path / "b.sqlite", config, dim, "oracle") as store:
        store.load_into(reloaded)
    assert_same_map(reloaded, never["b"][1])


def test_a_query_service_of_another_region_size_does_not_judge_the_shards_candidates(maps):
    """Shards of one-chunk regions, a query service configured with four-chunk ones (no
    --shards-config): the candidates come with their region size, so the mismatch is counted
    and the merge is left whole (the one map's targets), not cut by owners that are not the
    shards'."""
    one, shards, _, config, texts, _ = maps
    fanout = InProcessFanOut(shards, ShardConfig(shard_ids=SHARDS, region_chunks=4),
                             config.fusion.chunk_cells, config.fusion.resolution_m)
    request = wire.TextQueryRequest(text="x", memory="stm", top_k=5)
    answer = fanout.ask(None, texts[0], request, 5.0)
    expected = one.query(texts[0], "stm", 5, None)
    assert [(t.x_m, t.y_m) for t in answer.reply.targets] == \
        [(t.x_m, t.y_m) for t in expected.targets]
    assert fanout.region_mismatch == 1 and fanout.candidates_not_theirs == 0
    same = InProcessFanOut(shards, ShardConfig(shard_ids=SHARDS, region_chunks=1),
                           config.fusion.chunk_cells, config.fusion.resolution_m)
    same.ask(None, texts[0], request, 5.0)
    assert same.region_mismatch == 0
