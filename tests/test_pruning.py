"""Exact targets without a full scan: the chunk bounds by hand, and the pruned pass's targets
against the exhaustive pass's on random maps, room-shaped maps and maps built from a
scenario's frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crossmaps.bench.bigmap import room_site, same_object
from crossmaps.bench.mapping import submap_pieces, synthetic_layer
from crossmaps.services.encoder.embedder import FrameForEncoding
from crossmaps.services.encoder.oracle import LabelOracleEmbedder
from crossmaps.services.mapper import pruning, scoring
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.sim.scenario import PlacedObject, load_scenario
from crossmaps.shared.sim.world import SimWorld
from crossmaps.shared.tiles import TileLayout


def test_chunk_bound_by_hand():
    # One cluster of e_x and e_y in 3-d: centre (0.5, 0.5, 0); the deviations +-(0.5, -0.5, 0)
    # span one basis vector u = (1, -1, 0) / sqrt(2), coordinates +-sqrt(2) / 2, no residual
    # but float16's rounding of u (1 / sqrt(2) = 0.70703125 + 3.6e-5 there).
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)
    bound = pruning.chunk_bound(d, rank=2, clusters=1)
    assert bound.centre.dtype == bound.basis.dtype == np.float16
    np.testing.assert_array_equal(bound.centre[0], [0.5, 0.5, 0.0])
    np.testing.assert_array_equal(np.abs(bound.basis[0, 0]), [0.70703125] * 2 + [0])
    np.testing.assert_array_equal(bound.basis[0, 1], 0.0)  # rank 1 is all there is
    np.testing.assert_allclose(sorted([bound.lo[0, 0], bound.hi[0, 0]]),
                               [-0.70703125, 0.70703125], atol=1e-6)
    assert 0.0 < bound.residual[0] < 5e-4  # |e| = 0.71 times float16's 4.9e-4 at most
    # q = (0.6, 0, 0.8): q.c = 0.3, |p| = 0.6 / sqrt(2), box term 0.6 / sqrt(2) * sqrt(2) / 2
    # = 0.3, so q.d in [0, 0.6] (exactly the two products, 0.6 and 0), plus the margin.
    q = np.array([0.6, 0.0, 0.8], np.float32)
    low, high = pruning.product_bounds([bound], q)
    assert low[0] == pytest.approx(0.0 - pruning.PRODUCT_MARGIN, abs=3e-4)
    assert high[0] == pytest.approx(0.6 + pruning.PRODUCT_MARGIN, abs=3e-4)
    assert low[0] <= -pruning.PRODUCT_MARGIN and high[0] >= 0.6 + pruning.PRODUCT_MARGIN
    # Two clusters: e_x is the first pivot (farthest from the mean, the first of a tie), e_y
    # lies sqrt(2) from it, so each is a cluster of one: the bounds are the products.
    two = pruning.chunk_bound(d, rank=2, clusters=2)
    np.testing.assert_array_equal(two.centre, d)
    np.testing.assert_array_equal(two.residual, 0.0)
    low, high = pruning.product_bounds([two], q)
    assert low[0] == pytest.approx(-pruning.PRODUCT_MARGIN, abs=1e-6)
    assert high[0] == pytest.approx(0.6 + pruning.PRODUCT_MARGIN, abs=3e-4)
    # Three clusters asked of two directions: the third stays absent.
    assert np.isneginf(pruning.chunk_bound(d, rank=2, clusters=3).residual[2])


def test_chunk_bound_holds_every_product_with_a_residual():
    rng = np.random.default_rng(3)
    for rank, clusters in ((0, 1), (2, 1), (2, 8), (4, 3)):
        d = rng.normal(size=(200, 64)).astype(np.float32)
        d[:100] += 3.0 * rng.normal(size=64).astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        bound = pruning.chunk_bound(d, rank=rank, clusters=clusters)
        for _ in range(20):
            q = rng.normal(size=64).astype(np.float32)
            q /= np.linalg.norm(q)
            low, high = pruning.product_bounds([bound], q)
            products = d.astype(np.float64) @ q
            assert low[0] <= products.min() and products.max() <= high[0]


def _exhaustive(placed, q, now_s, config, k, memory="stm"):
    scores = scoring.score_layers(placed, q, now_s, config)
    return scoring.top_targets(scores, k, config.query.target_separation_m, memory)


def _pruned(placed, q, now_s, config, k, memory="stm", cache=None, index=None):
    stats = pruning.PruneStats()
    targets = pruning.pruned_targets(
        placed, q, now_s, config, cache or scoring.ScoringCache(), index or pruning.BoundIndex(),
        k, config.query.target_separation_m, memory, stats)
    return targets, stats


CONFIGS = {
    "float16": MappingConfig(),
    "float32-no-background": MappingConfig().replace(
        fusion={"embedding_dtype": "float32"}, query={"target_contrast_quantile": None}),
    "quantile-0.9": MappingConfig().replace(query={"target_contrast_quantile": 0.9}),
    "sampled-background": MappingConfig().replace(query={"target_contrast_cells": 2000}),
    "int8-sampled": MappingConfig().replace(fusion={"embedding_dtype": "int8"},
                                            query={"target_contrast_cells": 1500}),
    "float32-sampled": MappingConfig().replace(fusion={"embedding_dtype": "float32"},
                                               query={"target_contrast_cells": 999}),
}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_random_single_layer_maps_give_the_exhaustive_targets(name):
    config = CONFIGS[name]
    rng = np.random.default_rng(11)
    for cells in (1, 7, 3000):
        placed = [scoring.PlacedLayer(synthetic_layer(cells, 32, config, rng), np.eye(4), True)]
        cache, index = scoring.ScoringCache(), pruning.BoundIndex()
        for k in (1, 3, 5):
            q = rng.normal(size=32)
            targets, _ = _pruned(placed, q, 0.0, config, k, cache=cache, index=index)
            assert targets == _exhaustive(placed, q, 0.0, config, k)


@pytest.mark.parametrize(("name", "gather_rows"), [
    *((name, pruning.GATHER_ROWS) for name in sorted(CONFIGS)),
    # 97 rows a block: a sampled background's rows gathered across many blocks and chunks.
    ("sampled-background", 97), ("int8-sampled", 97)])
def test_room_sites_with_overlapping_rovers_give_the_exhaustive_targets(name, gather_rows,
                                                                       monkeypatch):
    monkeypatch.setattr(pruning, "GATHER_ROWS", gather_rows)
    config = CONFIGS[name]
    rng = np.random.default_rng(5)
    placed, protos = room_site(20_000, 48, config, rng, overlap=0.2)
    cache, index = scoring.ScoringCache(), pruning.BoundIndex()
    for kind in range(0, protos.shape[0], 3):
        q = protos[kind] + 0.3 * rng.normal(size=48) / math.sqrt(48)
        for k in (1, 5):
            targets, stats = _pruned(placed, q, 0.0, config, k, cache=cache, index=index)
            assert targets == _exhaustive(placed, q, 0.0, config, k)
            assert len(targets) >= 1
    assert stats.groups and stats.chunks_multiplied


def test_bounds_prune_a_room_site():
    config = CONFIGS["sampled-background"]
    rng = np.random.default_rng(6)
    placed, protos = room_site(40_000, 48, config, rng, overlap=0.2)
    cache, index = scoring.ScoringCache(), pruning.BoundIndex()
    scored = []
    for kind in range(protos.shape[0] - 10, protos.shape[0]):  # object kinds
        _, stats = _pruned(placed, protos[kind], 0.0, config, 1, cache=cache, index=index)
        assert stats.cells_sampled == 2000
        scored.append(stats.cells_scored / stats.cells)
    # A question about one kind of object scores the chunks that may hold it, not the site.
    assert np.median(scored) < 0.5


def test_rotated_overlapping_submaps_give_the_exhaustive_targets():
    config = MappingConfig()
    rng = np.random.default_rng(8)
    placed = [scoring.PlacedLayer(layer, pose, True)
              for layer, pose in submap_pieces(6000, 6, 24, config, rng)]
    for _ in range(6):
        q = rng.normal(size=24)
        targets, _ = _pruned(placed, q, 0.0, config, 4)
        assert targets == _exhaustive(placed, q, 0.0, config, 4)


def test_a_map_that_changed_gets_new_bounds_and_the_same_targets_as_exhaustive():
    config = MappingConfig()
    rng = np.random.default_rng(9)
    placed, protos = room_site(8000, 32, config, rng)
    cache, index = scoring.ScoringCache(), pruning.BoundIndex()
    q = protos[-1]
    assert _pruned(placed, q, 0.0, config, 3, cache=cache, index=index)[0] == \
        _exhaustive(placed, q, 0.0, config, 3)
    built = index.built
    chunk = next(iter(placed[0].layer))
    chunk.direction[: chunk.size] = protos[-1]  # the asked-for kind everywhere in one chunk
    chunk.touch()
    targets, _ = _pruned(placed, q, 0.0, config, 3, cache=cache, index=index)
    assert index.built == built + 1
    assert targets == _exhaustive(placed, q, 0.0, config, 3)


def test_bounds_warmed_ahead_are_those_a_pass_would_make():
    """`warm` makes at most its budget of the bounds not current and keeps every other; a
    pass after it finds them made (nothing built again) and gives the exhaustive targets."""
    config = MappingConfig()
    rng = np.random.default_rng(4)
    placed, protos = room_site(6000, 32, config, rng)
    chunks = [chunk for p in placed for chunk in p.layer if chunk.size]
    index = pruning.BoundIndex()
    assert index.stale(chunks) == chunks
    assert index.warm(chunks, 3) == 3 and len(index.stale(chunks)) == len(chunks) - 3
    assert index.warm(chunks, 10**6) == len(chunks) - 3 and index.stale(chunks) == []
    built = index.built
    chunks[0].touch()  # written: its bound is out of date, the others' stay
    assert index.stale(chunks) == [chunks[0]]
    assert index.warm(chunks, 10**6) == 1
    fresh = pruning.BoundIndex()
    rows, fresh_rows = index.rows(chunks), fresh.rows(chunks)
    assert index.built == built + 1
    for got, want in zip(index.product_bounds(protos[-1]), fresh.product_bounds(protos[-1]),
                         strict=True):
        np.testing.assert_array_equal(got[rows], want[fresh_rows])
    q = protos[-1]
    targets, _ = _pruned(placed, q, 0.0, config, 3, index=index)
    assert index.built == built + 1
    assert targets == _exhaustive(placed, q, 0.0, config, 3)


def test_a_batch_of_chunks_takes_just_the_rows_it_needs():
    """`rows` of chunks never seen makes room for them at once (not doubling: 11,000 chunks
    of a 10 M-cell map took 16,384 rows), one chunk at a time grows by an eighth or more, and
    either way every chunk's bound is the same."""
    config = MappingConfig()
    placed, protos = room_site(40_000, 32, config, np.random.default_rng(4))
    chunks = [chunk for p in placed for chunk in p.layer if chunk.size]
    assert len(chunks) > 32  # past the first growth of one at a time
    batch, single = pruning.BoundIndex(), pruning.BoundIndex()
    batch_rows = batch.rows(chunks)
    assert batch._centres.shape[0] == len(chunks) and batch.nbytes == batch._centres.shape[0] \
        * sum(a[0].nbytes for a in (batch._centres, batch._basis, batch._lo, batch._hi,
                                     batch._residual))
    single_rows = np.concatenate([single.rows(chunks[:i + 1])[i:] for i in range(len(chunks))])
    assert len(chunks) <= single._centres.shape[0] < 2 * len(chunks)
    np.testing.assert_array_equal(batch_rows, single_rows)  # rows taken lowest first
    for got, want in zip(batch.product_bounds(protos[-1]), single.product_bounds(protos[-1]),
                         strict=True):
        np.testing.assert_array_equal(got[batch_rows], want[single_rows])


def test_a_big_map_prunes_once_its_bounds_are_warm(monkeypatch):
    from crossmaps.services.mapper import fleet as fleet_module

    monkeypatch.setattr(fleet_module, "PRUNED_STALE_CHUNKS", 2)
    config = MappingConfig().replace(query={"pruned_targets_min_cells": 1000})
    placed, _ = room_site(6000, 32, config, np.random.default_rng(4))
    fleet = FleetMap(config, 32)
    for i, p in enumerate(placed):
        fleet.rover(f"r{i}").ltm = p.layer
        fleet.set_map_T_odom(f"r{i}", p.map_T_layer)
    chunks = sum(len([c for c in p.layer if c.size]) for p in placed)
    assert not fleet.prunes("ltm")  # no bound made yet: the full pass answers
    assert fleet.warm_bounds(chunks - 2) == chunks - 2
    assert fleet.prunes("ltm") and not fleet.prunes("stm")  # an empty STM: too small
    assert fleet.warm_bounds(100) == 2 and fleet.warm_bounds(100) == 0


@pytest.fixture(scope="module")
def scenario_fleet():
    """A fleet map built from the first frames of a shipped scenario (oracle embeddings)."""
    oracle = LabelOracleEmbedder()
    world = SimWorld(load_scenario("small-clean"))
    config = MappingConfig()
    fleet = FleetMap(config, oracle.dim)
    layout = TileLayout.from_config(config.tiling, world.intrinsics.width,
                                    world.intrinsics.height)
    for i, frame in enumerate(world):
        if i >= 40:
            break
        tiles = oracle.embed_tiles([FrameForEncoding(frame.rgb, frame.class_image,
                                                     frame.class_names, frame.stamp_s)], layout)
        fleet.integrate("r", frame.stamp_s, frame.depth_m, frame.intrinsics,
                        frame.odom_T_camera, tiles[0], layout)
    return fleet, oracle, world


def test_scenario_maps_give_the_exhaustive_targets(scenario_fleet):
    fleet, oracle, world = scenario_fleet
    now = fleet.last_update_s
    found = 0
    for memory in ("stm", "ltm"):
        placed = fleet.placed_layers(memory)
        if not placed:
            continue
        for config in (fleet.config, fleet.config.replace(query={"target_contrast_cells": 500})):
            cache, index = scoring.ScoringCache(), pruning.BoundIndex()
            for name in world.class_names:
                q = oracle.embed_text([f"a {name}"])[0]
                targets, _ = _pruned(placed, q, now, config, 5, memory, cache, index)
                assert targets == _exhaustive(placed, q, now, config, 5, memory)
                found += len(targets)
    assert found > 0


def test_two_top1_targets_agree_when_they_send_a_robot_to_the_same_object():
    # Two 1 m boxes, centred at x = 0 and x = 3; the eval's top-1 radius is 0.5 m.
    boxes = [PlacedObject(i, "crate", (x, 0.0), (1.0, 1.0, 0.5), "box", 0.0, 0.0, True)
             for i, x in enumerate((0.0, 3.0))]

    def at(x: float, y: float = 0.0) -> scoring.Target:
        return scoring.Target(x, y, 1.0, 1.0, "ltm", 0.5)

    assert same_object(at(0.9), at(-0.2), boxes, 0.5)  # 0.4 m off and inside the first box
    assert not same_object(at(0.9), at(2.2), boxes, 0.5)  # the first box against the second
    # 1.1 and 0.9 m from the boxes: on neither, so they agree only within the separation
    assert same_object(at(1.6), at(1.6, 0.3), boxes, 0.5)
    assert not same_object(at(1.6, 0.9), at(1.6, -0.9), boxes, 0.5)
    assert not same_object(at(1.6), at(0.0), boxes, 0.5)


@pytest.mark.parametrize("overlap", [0.2, None])
def test_groups_made_a_block_at_a_time_are_those_made_at_once(overlap, monkeypatch):
    """`_make_groups` works on GROUP_BLOCK_ENTRIES entries (whole groups) at a time: tiny
    blocks (a group or a few each) give the pairs, rho, weights and zero norms of one block,
    bit for bit, where layers compose (map tiles) and for a single layer (chunks)."""
    config = CONFIGS["int8-sampled"]
    rng = np.random.default_rng(12)
    placed, _ = room_site(6000, 24, config, rng, overlap=overlap or 0.2)
    if overlap is None:
        placed = placed[:1]
    layers = scoring._occupied(placed)
    chunks = [chunk for _, layer_chunks in layers for chunk in layer_chunks]
    state = scoring.ScoringCache().state(layers, 0.0, config)
    assert (state.columns is None) == (overlap is None)
    made = {}
    for block in (1 << 30, 50, 1):
        monkeypatch.setattr(pruning, "GROUP_BLOCK_ENTRIES", block)
        made[block] = pruning._make_groups(state, chunks)
    for block in (50, 1):
        for name in ("columns", "scale", "pair_bounds", "pair_chunk", "rho", "zero_norm",
                     "best_weight"):
            assert np.array_equal(getattr(made[block], name), getattr(made[1 << 30], name)), name
    assert made[1].pair_chunk.size >= made[1].pair_bounds.size - 1 > 1
