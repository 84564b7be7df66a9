"""Views' core (`services/mapper/views.py`): the answer-changed rules against hand-computed
cases, leases and intervals, the views file, batched answers against lone queries, and the
explorer's cell quality and targets."""

import math

import numpy as np
import pytest

from crossmaps.services.mapper import rules
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.views import (
    ExploreCells,
    ViewError,
    ViewRegistry,
    ViewsConfig,
    answer_changed,
    boxes_touch,
    explore_cells,
    explore_targets,
    score_views,
    targets_changed,
    view_targets,
)
from crossmaps.shared import wire
from tests.helpers import random_frame, small_config

SEP = 0.5
STEP = 0.1


def _t(x: float, y: float, confidence: float = 0.55) -> wire.Target:
    return wire.Target(x_m=x, y_m=y, score=0.3, confidence=confidence, memory="ltm",
                       probability=0.5)


def _spec(texts=("a chair",), *, region=None, interval=1.0, lease=10.0, intent="inspect",
          top_k=3, memory="fused") -> wire.ViewSpec:
    return wire.ViewSpec(texts=tuple(texts), memory=memory, top_k=top_k, region_m=region,
                         intent=intent, min_interval_s=interval, lease_s=lease)


# -- answer changed ---------------------------------------------------------------------------

def test_unchanged_targets_are_no_change() -> None:
    old = [_t(1.0, 1.0), _t(3.0, 0.0)]
    assert not targets_changed(old, list(old), SEP, STEP)
    # Reordered (ranks swapped) is the same set of places.
    assert not targets_changed(old, old[::-1], SEP, STEP)


def test_a_target_that_appears_or_disappears_is_a_change() -> None:
    old = [_t(1.0, 1.0)]
    assert targets_changed(old, [*old, _t(3.0, 0.0)], SEP, STEP)
    assert targets_changed(old, [], SEP, STEP)
    assert targets_changed([], old, SEP, STEP)


def test_a_move_counts_past_the_separation_only() -> None:
    old = [_t(1.0, 1.0)]
    # 0.3 right and 0.4 up: 0.5 m, exactly the separation, is no move; 0.3, 0.4001 is.
    assert not targets_changed(old, [_t(1.3, 1.4)], SEP, STEP)
    assert targets_changed(old, [_t(1.3, 1.4001)], SEP, STEP)


def test_a_confidence_counts_when_it_crosses_a_step() -> None:
    old = [_t(1.0, 1.0, 0.51)]
    assert not targets_changed(old, [_t(1.0, 1.0, 0.59)], SEP, STEP)  # both in [0.5, 0.6)
    assert targets_changed(old, [_t(1.0, 1.0, 0.61)], SEP, STEP)
    assert targets_changed(old, [_t(1.0, 1.0, 0.49)], SEP, STEP)
    assert not targets_changed([_t(0, 0, 0.3)], [_t(0, 0, 0.3 + 1e-12)], SEP, STEP)


def test_explore_targets_match_on_their_reason() -> None:
    a = wire.ExploreTarget(x_m=1.0, y_m=1.0, reason="frontier", priority=3.0, cells=3)
    b = wire.ExploreTarget(x_m=1.0, y_m=1.0, reason="single_view", priority=3.0, cells=3)
    assert not targets_changed([a], [a], SEP, STEP)
    assert targets_changed([a], [b], SEP, STEP)


def test_the_first_answer_and_a_changed_text_are_changes() -> None:
    answer = wire.ViewAnswer(view_id="v", seq=1, stamp_s=1.0, answers=(
        wire.TextAnswer(text="a chair", targets=(_t(1, 1),)),), explore=(),
        changed_wall_s=1.0, answered_wall_s=1.0)
    same = [wire.TextAnswer(text="a chair", targets=(_t(1.1, 1.0),))]
    assert answer_changed(None, same, [], SEP, STEP)
    assert not answer_changed(answer, same, [], SEP, STEP)
    assert answer_changed(answer, [wire.TextAnswer(text="a desk", targets=(_t(1, 1),))], [],
                          SEP, STEP)


def test_boxes_touch() -> None:
    region = (0.0, 0.0, 2.0, 2.0)
    assert boxes_touch(None, (5.0, 5.0, 6.0, 6.0))
    assert boxes_touch(region, None)
    assert boxes_touch(region, (2.0, 2.0, 3.0, 3.0))  # a shared corner
    assert not boxes_touch(region, (2.01, 0.0, 3.0, 1.0))
    assert not boxes_touch(region, (-1.0, -1.0, 1.0, -0.01))


# -- registry -----------------------------------------------------------------------------------

def test_a_lease_is_renewed_by_use_and_runs_out() -> None:
    views = ViewRegistry()
    view = views.create(_spec(lease=10.0), np.ones((1, 4)), 4, now_wall_s=100.0)
    assert view.expires_wall_s == 110.0
    assert views.get(view.view_id, 105.0) is view
    assert view.expires_wall_s == 115.0
    assert views.expire(114.9) == []
    assert views.expire(115.0) == [view.view_id]
    assert views.get(view.view_id, 115.0) is None


def test_a_marked_view_is_due_once_per_interval() -> None:
    views = ViewRegistry()
    view = views.create(_spec(interval=1.0), np.ones((1, 4)), 4, 0.0, "v1")
    assert views.due(0.0) == [view]  # new: answered at once
    first = views.record(view, 1.0, [wire.TextAnswer("a chair", (_t(1, 1),))], [], 0.0, 0.0,
                         SEP)
    assert first is not None and first.seq == 1
    assert views.due(0.5) == []  # nothing marked
    assert views.mark_changed((0.0, 0.0, 1.0, 1.0), 0.2) == 1
    assert views.mark_changed((0.0, 0.0, 1.0, 1.0), 0.3) == 0  # marked already: kept 0.2
    assert views.due(0.5) == []  # marked, but within its interval
    assert views.next_due_s(0.5) == pytest.approx(0.5)
    assert views.due(1.0) == [view]
    # The same answer again: no event, and the mark is cleared.
    assert views.record(view, 2.0, [wire.TextAnswer("a chair", (_t(1.1, 1),))], [], 1.0,
                        1.0, SEP) is None
    assert view.seq == 1 and views.due(5.0) == []
    views.mark_changed(None, 3.0)
    moved = views.record(view, 3.0, [wire.TextAnswer("a chair", (_t(2, 1),))], [], 5.0, 3.5,
                         SEP)
    assert moved is not None and (moved.seq, moved.changed_wall_s) == (2, 3.0)


def test_a_change_marked_while_a_pass_answers_stays_owed() -> None:
    views = ViewRegistry()
    view = views.create(_spec(interval=1.0), np.ones((1, 4)), 4, 0.0, "v1")
    views.begin([view])
    # A frame fused while the pass reads the map: the pass may not see it.
    assert views.mark_changed(None, 0.4) == 1
    assert views.mark_changed(None, 0.5) == 0  # owed already: kept 0.4
    first = views.record(view, 1.0, [wire.TextAnswer("a chair", ())], [], 1.0, 1.0, SEP)
    assert first is not None and first.changed_wall_s == 0.0  # the creation it answered
    assert view.changed_wall_s == 0.4 and views.due(2.0) == [view]  # still marked
    # Answered again without a change meanwhile: the mark is cleared.
    views.begin([view])
    views.record(view, 2.0, [wire.TextAnswer("a chair", ())], [], 2.0, 2.0, SEP)
    assert view.changed_wall_s is None and views.due(5.0) == []
    # A change before the pass began is the pass's own (marked as ever).
    views.mark_changed(None, 3.0)
    views.begin([view])
    views.record(view, 3.0, [wire.TextAnswer("a chair", ())], [], 5.0, 5.0, SEP)
    assert view.changed_wall_s is None


def test_a_pass_waits_for_queued_frames_until_its_oldest_change_is_old() -> None:
    views = ViewRegistry()
    a = views.create(_spec(), np.ones((1, 4)), 4, 0.0, "a")
    b = views.create(_spec(), np.ones((1, 4)), 4, 0.0, "b")
    for view in (a, b):
        views.record(view, None, [wire.TextAnswer("a chair", ())], [], 0.0, 0.0, SEP)
    assert views.oldest_change_wall_s() is None
    assert views.fusion_first_s(3, 10.0, 0.15) == 0.0  # nothing to answer
    views.mark_changed(None, 10.0)
    b.changed_wall_s = 10.05  # marked later
    assert views.oldest_change_wall_s() == 10.0
    assert views.fusion_first_s(0, 10.02, 0.15) == 0.0  # no frame waits: go
    assert views.fusion_first_s(2, 10.02, 0.15) == pytest.approx(0.13)  # 10.0 + 0.15 - 10.02
    assert views.fusion_first_s(2, 10.2, 0.15) == 0.0  # the oldest change waited enough


def test_new_and_restored_views_are_fresh_until_answered(tmp_path) -> None:
    views = ViewRegistry()
    old = views.create(_spec(), np.ones((1, 4)), 4, 0.0, "old")
    views.record(old, 1.0, [wire.TextAnswer("a chair", ())], [], 0.0, 0.0, SEP)
    views.mark_changed(None, 1.0)  # marked, but answered before: due, not fresh
    new = views.create(_spec(), np.ones((1, 4)), 4, 1.0, "new")
    assert views.fresh() == [new] and [v.view_id for v in views.due(5.0)] == ["old", "new"]
    views.record(new, 1.0, [wire.TextAnswer("a chair", ())], [], 2.0, 2.0, SEP)
    assert views.fresh() == []
    views.save(tmp_path / "views.json")
    restored = ViewRegistry()
    restored.load(tmp_path / "views.json", 3.0)
    assert {v.view_id for v in restored.fresh()} == {"old", "new"}  # answered again at once


def test_the_map_lock_counts_the_acquisitions_that_waited() -> None:
    import threading

    from crossmaps.services.mapper.node import WaitedLock

    lock = WaitedLock()
    with lock, lock:  # re-entrant, and nobody else wanted it
        pass
    assert lock.waits == 0
    held, release = threading.Event(), threading.Event()

    def hold() -> None:
        with lock:
            held.set()
            release.wait(10)

    holder = threading.Thread(target=hold)
    holder.start()
    held.wait(10)
    threading.Timer(0.2, release.set).start()
    with lock:  # waits for the holder
        pass
    holder.join(10)
    assert lock.waits == 1


def test_a_change_outside_a_region_marks_nothing() -> None:
    views = ViewRegistry()
    view = views.create(_spec(region=(0.0, 0.0, 1.0, 1.0)), np.ones((1, 4)), 4, 0.0)
    views.record(view, None, [wire.TextAnswer("a chair", ())], [], 0.0, 0.0, SEP)
    assert views.mark_changed((3.0, 3.0, 4.0, 4.0), 1.0) == 0
    assert views.mark_changed((0.5, 0.5, 4.0, 4.0), 1.0) == 1


def test_bad_views_are_refused() -> None:
    views = ViewRegistry(ViewsConfig(max_views=1))
    with pytest.raises(ViewError, match="width 3, the map's is 4"):
        views.create(_spec(), np.ones((1, 3)), 4, 0.0)
    views.create(_spec(), np.ones((1, 4)), 4, 0.0, "a")
    views.create(_spec(), np.ones((1, 4)), 4, 0.0, "a")  # a replacement is no new view
    with pytest.raises(ViewError, match="at most 1 views"):
        views.create(_spec(), np.ones((1, 4)), 4, 0.0, "b")
    with pytest.raises(wire.WireError, match="needs at least one text"):
        _spec(texts=())


def test_views_survive_in_their_file(tmp_path) -> None:
    path = tmp_path / "map.sqlite.views.json"
    views = ViewRegistry()
    rng = np.random.default_rng(0)
    kept = views.create(_spec(texts=("a chair", "a desk"), region=(0.0, 0.0, 1.0, 2.0)),
                        rng.normal(size=(2, 4)), 4, 0.0, "kept")
    views.create(_spec(lease=5.0), rng.normal(size=(1, 4)), 4, 0.0, "short")
    views.create(_spec(texts=(), intent="explore"), np.zeros((0, 4)), 4, 0.0, "explorer")
    kept.seq = 7
    views.save(path)
    again = ViewRegistry()
    assert again.load(path, now_wall_s=6.0) == 2  # "short" ran out meanwhile
    restored = again.views["kept"]
    assert restored.spec == kept.spec and restored.seq == 7
    assert np.array_equal(restored.embeddings, kept.embeddings.astype(np.float32))
    assert restored.changed_wall_s == 6.0  # answered again at once
    assert again.views["explorer"].embeddings.shape == (0, 4)
    path.write_text('{"version": 99, "views": []}')
    with pytest.raises(ViewError, match="version 99"):
        ViewRegistry().load(path, 0.0)
    path.write_text("not json")
    with pytest.raises(ViewError, match="not readable"):
        ViewRegistry().load(path, 0.0)


# -- answers ------------------------------------------------------------------------------------

def _fleet(seed: int = 3, frames: int = 6, dim: int = 8) -> FleetMap:
    rng = np.random.default_rng(seed)
    config = small_config()
    fleet = FleetMap(config, dim)
    for i in range(frames):
        depth, intrinsics, pose, embeddings, layout = random_frame(rng, config, dim)
        fleet.integrate(f"r{i % 2}", float(i), depth, intrinsics, pose, embeddings, layout)
    return fleet


def test_views_answered_in_one_batch_answer_as_lone_queries() -> None:
    """Differential: a pass's answers are each text's `fleet.query` alone, also for views
    that share a question (scored once) with another top_k, region or memory, or all three
    alike (answered once), and for a question asked twice within one view."""
    fleet = _fleet()
    rng = np.random.default_rng(9)
    views = ViewRegistry()
    vectors = rng.normal(size=(6, 8))
    box = (-1.0, -1.0, 1.0, 1.0)
    made = [views.create(_spec(texts=[f"t{i}", f"u{i}"], memory=memory, top_k=k, region=region),
                         vectors[rows], 8, 0.0)
            for i, (memory, k, region, rows) in enumerate([
                ("stm", 3, None, [0, 1]), ("fused", 5, None, [2, 3]),
                ("fused", 2, box, [4, 2]), ("ltm", 4, None, [5, 0]),
                ("stm", 1, (0.0, -2.0, 3.0, 2.0), [1, 1]), ("fused", 2, box, [4, 2]),
                ("fused", 5, box, [2, 3]), ("ltm", 4, None, [2, 3])])]
    scores = score_views(fleet, made)
    assert scores[made[1].view_id][0] is scores[made[2].view_id][1]  # one question, once
    memo: dict = {}
    batched = {v.view_id: view_targets(fleet, v, scores[v.view_id], memo) for v in made}
    # 16 texts; the sixth view repeats the third, and the fifth asks one question twice.
    assert sum(key[0] == "targets" for key in memo) == 13
    for view in made:
        for text, vector, answer in zip(view.spec.texts, view.embeddings,
                                        batched[view.view_id], strict=True):
            alone = fleet.query(vector, view.spec.memory, view.spec.top_k, view.spec.region_m)
            assert answer.text == text
            assert [(t.x_m, t.y_m, t.score, t.confidence) for t in answer.targets] == \
                [(t.x_m, t.y_m, t.score, t.confidence) for t in alone.targets]
    assert any(answer.targets for answers in batched.values() for answer in answers)


def _quality(cells, confidence, coverage, res=0.1) -> ExploreCells:
    n = len(cells)
    return ExploreCells(np.asarray(cells, np.int64), np.asarray(confidence, np.float32),
                        np.asarray(coverage, np.uint8), np.ones(n, np.uint32),
                        np.zeros(n, np.float32), res)


def test_a_frontier_is_the_observed_edge() -> None:
    # A 5 x 5 block of confident, many-view cells: its 16 border cells border unobserved
    # space, its 9 inner ones do not. One cluster (blocks of 5 cells).
    cells = [(x, y) for x in range(5) for y in range(5)]
    quality = _quality(cells, [0.9] * 25, [4] * 25)
    targets = explore_targets(quality, 5, ViewsConfig(cluster_m=0.5))
    assert [(t.reason, t.cells, t.priority) for t in targets] == [("frontier", 16, 16.0)]
    # The border's centroid is cell (2, 2); the border cells nearest it, 2 cells away, are
    # (0, 2), (2, 0), (2, 4), (4, 2): the lowest (x, y) wins, (0, 2), centre (0.05, 0.25).
    assert (targets[0].x_m, targets[0].y_m) == pytest.approx((0.05, 0.25))


def test_weak_and_single_view_cells_are_targets_with_their_reasons() -> None:
    # A 7 x 7 block: its inner 3 x 3 at (2..4, 2..4) has confidence 0.1 (weak); the cells
    # x = 5 inside (y 1..5) are seen from one bin; everything else is confident, many-view.
    cells, conf, cover = [], [], []
    for x in range(7):
        for y in range(7):
            cells.append((x, y))
            weak = 2 <= x <= 4 and 2 <= y <= 4
            conf.append(0.1 if weak else 0.9)
            cover.append(1 if (x == 5 and 1 <= y <= 5) else 4)
    config = ViewsConfig(cluster_m=0.3, low_confidence=0.3)
    targets = explore_targets(_quality(cells, conf, cover), 10, config)
    by_reason = {t.reason: t for t in targets}
    # Weak: 9 cells, shortfall (0.3 - 0.1) / 0.3 each: priority 6.
    assert by_reason["low_confidence"].cells == 9
    assert by_reason["low_confidence"].priority == pytest.approx(6.0, rel=1e-6)
    assert (by_reason["low_confidence"].x_m, by_reason["low_confidence"].y_m) == \
        pytest.approx((0.35, 0.35))
    # Single view: 5 cells, priority 2.5, centred at (5, 3).
    assert (by_reason["single_view"].cells, by_reason["single_view"].priority) == (5, 2.5)
    assert (by_reason["single_view"].x_m, by_reason["single_view"].y_m) == \
        pytest.approx((0.55, 0.35))
    # Frontier: the 24 border cells; ranked first.
    assert (targets[0].reason, targets[0].cells) == ("frontier", 24)
    # A region keeps only its cells (the weak block's lower-left corner alone: 4 cells).
    inside = explore_targets(_quality(cells, conf, cover), 10, config,
                             region_m=(0.2, 0.2, 0.4, 0.4))
    assert [(t.reason, t.cells) for t in inside] == [("low_confidence", 4)]


def test_small_clusters_are_noise() -> None:
    quality = _quality([(0, 0), (10, 10)], [0.1, 0.1], [1, 1])
    assert explore_targets(quality, 5, ViewsConfig(min_cluster_cells=3)) == []


def test_explore_cells_compose_the_layers_as_the_rules_say() -> None:
    fleet = _fleet(frames=4)
    quality = explore_cells(fleet, "stm")
    # Reference: per map cell, the decayed weights summed and masks OR'ed over layers.
    config, now = fleet.config, fleet.last_update_s
    weight: dict[tuple[int, int], float] = {}
    mask: dict[tuple[int, int], int] = {}
    for placed in fleet.placed_layers("stm"):
        assert np.array_equal(placed.map_T_layer, np.eye(4))
        for chunk in placed.layer:
            a = chunk.arrays()
            for cell, w, m, seen in zip(chunk.cells().tolist(), a["weight"], a["viewpoints"],
                                        a["last_seen_s"], strict=True):
                key = tuple(cell)
                decayed = float(w) * 2.0 ** (-(now - seen) / config.fusion.stm_half_life_s)
                weight[key] = weight.get(key, 0.0) + decayed
                mask[key] = mask.get(key, 0) | int(m)
    assert len(quality) == len(weight)
    for cell, c, cover in zip(quality.cells.tolist(), quality.confidence, quality.coverage,
                              strict=True):
        key = tuple(cell)
        want = rules.cell_confidence(np.array([weight[key]]), np.array([mask[key]], np.uint8),
                                     config.fusion)[0]
        assert c == pytest.approx(want, rel=1e-5)
        assert cover == bin(mask[key]).count("1")
    assert np.all(quality.age_s >= 0) and math.isfinite(float(quality.age_s.max()))


def test_in_the_simulator_the_explorer_points_where_the_map_is_thin() -> None:
    """small-clean, one rover: after its first 40 frames (one leg along y = 1.5 m, looking
    ahead) the best frontier targets lie in the room beside floor the map has not seen (truth:
    the room's cells not in the map), and weak or single-view places are targets too; after
    the whole lap (each row driven both ways) the room is covered: fewer unobserved floor
    cells, and less frontier and single-view priority left."""
    from crossmaps.shared.config import MappingConfig, TilingConfig
    from crossmaps.shared.sim.world import SimWorld
    from crossmaps.shared.tiles import TileLayout
    from crossmaps.tools.evaluation import encode_stream

    stream = encode_stream("small-clean", 1)
    world = SimWorld("small-clean", 0, 1)
    config = MappingConfig()
    res = config.fusion.resolution_m
    width, height = world.scenario.world.size_m
    room = {(x, y) for x in range(round(width / res)) for y in range(round(height / res))}
    fleet = FleetMap(config, stream.steps[0][0].tiles.shape[1],
                     default_map_T_odom=world.initial_map_T_odom)
    layout = TileLayout.from_config(TilingConfig(), world.scenario.camera.width,
                                    world.scenario.camera.height)
    views = ViewsConfig()

    def fuse(steps) -> tuple[list[wire.ExploreTarget], ExploreCells, set]:
        for (frame,) in steps:
            fleet.integrate("r0", frame.stamp_s, frame.depth_m, frame.intrinsics,
                            frame.odom_T_camera, frame.tiles, layout)
        quality = explore_cells(fleet, "stm")
        unseen = room - set(map(tuple, quality.cells.tolist()))
        return explore_targets(quality, 20, views), quality, unseen

    early, early_quality, early_unseen = fuse(stream.steps[:40])
    unseen = np.array(sorted(early_unseen), float)
    # The best five: a wall's far side borders unseen space too (the map keeps no heights to
    # tell a wall from floor), but its frontier is a thin line, ranked below the open floor's.
    frontier = [t for t in early if t.reason == "frontier"][:5]
    assert len(frontier) == 5, early
    for target in frontier:
        assert 0.0 < target.x_m < width and 0.0 < target.y_m < height, target
        nearest = np.min(np.hypot((unseen[:, 0] + 0.5) * res - target.x_m,
                                  (unseen[:, 1] + 0.5) * res - target.y_m))
        assert nearest <= 1.5 * res, (target, nearest)
    assert {t.reason for t in early} >= {"frontier", "single_view"}

    late, late_quality, late_unseen = fuse(stream.steps[40:])

    def priority(targets, reason):
        return sum(t.priority for t in targets if t.reason == reason)

    assert len(late_unseen) < 0.7 * len(early_unseen), (len(late_unseen), len(early_unseen))
    assert priority(late, "frontier") < priority(early, "frontier")
    assert np.mean(late_quality.coverage) > np.mean(early_quality.coverage)


def test_views_passes_after_each_frame_answer_as_a_fresh_full_pass() -> None:
    """Differential, frame by frame: three rovers (their submaps placed apart and turned, so
    layers overlap) fuse one frame at a time; after each, the views' pass, whose caches
    compose only the tiles the frame changed, gives cell scores array_equal to `scores_many`
    with fresh caches on the same map, and the same answers as that fresh pass's targets."""
    from crossmaps.services.mapper import scoring
    from crossmaps.shared.config import MappingConfig, TilingConfig
    from crossmaps.shared.sim.scenario import load_scenario
    from crossmaps.shared.sim.world import SimWorld
    from crossmaps.shared.tiles import TileLayout
    from crossmaps.tools.evaluation import _embedders, encode_stream

    spec = load_scenario("small-clean")
    stream = encode_stream(spec, 3, max_frames=14)
    texts = [q.text for q in spec.queries][:4]
    vectors = _embedders(spec, 1)[0].embed_text(texts)
    fleet = FleetMap(MappingConfig(), stream.steps[0][0].tiles.shape[1])
    for i in range(3):
        fleet.set_map_T_odom(f"r{i}", SimWorld(spec, i, 3).initial_map_T_odom)
    layout = TileLayout.from_config(TilingConfig(), spec.camera.width, spec.camera.height)
    registry = ViewRegistry()
    width, height = spec.world.size_m
    made = [registry.create(_spec(texts=[texts[i % len(texts)]], memory=memory, top_k=3,
                                  region=None if i % 3 else (0.0, 0.0, width / 2, height)),
                            vectors[i % len(texts)][None], vectors.shape[1], 0.0)
            for i, memory in enumerate(["fused", "stm", "ltm", "fused", "fused", "stm"])]
    for step in stream.steps:
        for rover, frame in enumerate(step):
            fleet.integrate(f"r{rover}", frame.stamp_s, frame.depth_m, frame.intrinsics,
                            frame.odom_T_camera, frame.tiles, layout)
            scores = score_views(fleet, made)
            answers = {v.view_id: view_targets(fleet, v, scores[v.view_id]) for v in made}
            kept = fleet._score_caches
            fleet._score_caches = {m: scoring.ScoringCache() for m in kept}
            try:
                for view in made:
                    fresh = fleet.scores_many(view.embeddings, view.spec.memory)[0]
                    mine = scores[view.view_id][0]
                    for name in ("cells", "cosine", "coherence", "confidence", "heat", "rank"):
                        assert np.array_equal(getattr(mine, name), getattr(fresh, name)), name
                    alone = fleet.targets(fresh, view.spec.memory, view.spec.top_k,
                                          view.spec.region_m)
                    assert [(t.x_m, t.y_m, t.score, t.confidence)
                            for t in answers[view.view_id][0].targets] == \
                        [(t.x_m, t.y_m, t.score, t.confidence) for t in alone.targets]
            finally:
                fleet._score_caches = kept
    assert len(kept["stm"]._map_chunks) > 0  # the rovers' STM layers composed in tiles
    assert any(answers[v.view_id][0].targets for v in made)
