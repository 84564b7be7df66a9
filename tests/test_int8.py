"""int8 storage of cell directions: the code by hand, fusion and queries against float16 on
the same frames, a store round trip, and targets unchanged by the pruned pass."""

import math

import numpy as np
import pytest

from crossmaps.services.mapper import cells as cells_module
from crossmaps.services.mapper import scoring
from crossmaps.services.mapper.cells import CellLayer, dequantize, fusion_dither, quantize
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.store import MapStore, snapshot_dirty
from tests.helpers import random_frame, small_config

DIM = 16


def test_quantize_by_hand():
    # (0.6, -0.8, 0): 127 / 0.8 = 158.75 -> codes rint(95.25, -127, 0) = (95, -127, 0), scale
    # 1 / |codes| = 1 / sqrt(95^2 + 127^2); a zero row stays zero.
    codes, scale = quantize(np.array([[0.6, -0.8, 0.0], [0.0, 0.0, 0.0]]))
    np.testing.assert_array_equal(codes, [[95, -127, 0], [0, 0, 0]])
    assert codes.dtype == np.int8
    assert scale[0] == pytest.approx(1 / math.sqrt(95**2 + 127**2))
    assert scale[1] == 0.0
    decoded = dequantize(codes, scale)
    assert np.linalg.norm(decoded[0]) == pytest.approx(1.0, abs=1e-6)
    # Half a code step per component at most: 0.8 / 127 / 2 before the renormalisation.
    assert np.abs(decoded[0] - [0.6, -0.8, 0.0]).max() < 0.8 / 127
    np.testing.assert_array_equal(decoded[1], 0.0)


def test_dithered_quantize_by_hand():
    # 127 / 0.8 = 158.75: (0.6, -0.8, 0.1) -> (95.25, -127, 15.875); + dither (0.8, 0.5, 0.1)
    # -> floor(96.05, -126.5, 15.975) = (96, -127, 15).
    codes, scale = quantize(np.array([[0.6, -0.8, 0.1]]), np.array([[0.8, 0.5, 0.1]], np.float32))
    np.testing.assert_array_equal(codes, [[96, -127, 15]])
    assert scale[0] == pytest.approx(math.sqrt(0.6**2 + 0.8**2 + 0.1**2)
                                     / math.sqrt(96**2 + 127**2 + 15**2))


def test_the_fusion_dither_is_a_function_of_the_cell_and_its_count():
    cells = np.array([[0, 0], [5, -3], [0, 0]])
    first = fusion_dither(cells, np.array([1, 1, 2]), 8)
    np.testing.assert_array_equal(first, fusion_dither(cells, np.array([1, 1, 2]), 8))
    assert first.shape == (3, 8) and first.dtype == np.float32
    assert ((first >= 0) & (first < 1)).all()
    assert not np.array_equal(first[0], first[1])  # another cell
    assert not np.array_equal(first[0], first[2])  # the same cell, one more observation


def _turning_fleet(dtype: str, frames: int = 120):
    """One view fused `frames` times while its tiles' embedding turns from e1 to e2."""
    dim = 384
    config = small_config().replace(fusion={"embedding_dtype": dtype})
    fleet = FleetMap(config, dim)
    rng = np.random.default_rng(3)
    depth, intrinsics, pose, _, layout = random_frame(rng, config, dim, nan_fraction=0.0)
    e1, e2 = rng.normal(size=(2, dim))
    for i in range(frames):
        a = i / (frames - 1)
        emb = (1 - a) * e1 + a * e2 + 0.02 * rng.normal(size=(layout.tile_count, dim))
        fleet.integrate("a", 0.1 * i, depth, intrinsics, pose, emb.astype(np.float32), layout)
    return fleet.scores(e2, "stm").cosine


def test_int8_fusion_follows_a_slowly_turning_direction(monkeypatch):
    """Each update turns a cell's direction by less than half a code step: rounded to
    nearest, the codes never move (measured: cosine error 0.14 at worst, 0.03 on average);
    dithered, they follow float32 storage."""
    exact = _turning_fleet("float32")
    error = np.abs(_turning_fleet("int8") - exact)
    assert error.max() < 0.02 and error.mean() < 0.003
    monkeypatch.setattr(cells_module, "fusion_dither",
                        lambda cells, count, dim: np.full((len(cells), dim), 0.5, np.float32))
    nearest = np.abs(_turning_fleet("int8") - exact)
    assert nearest.max() > 0.05 and nearest.mean() > 0.01


def test_a_chunk_keeps_codes_and_scales_and_costs_half_of_float16():
    rng = np.random.default_rng(0)
    layers = {dtype: CellLayer(384, 0.1, 8, dtype) for dtype in ("float16", "int8")}
    cells = np.stack([np.arange(64) % 8, np.arange(64) // 8], axis=1)
    v = rng.normal(size=(64, 384))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for layer in layers.values():
        refs = layer.locate(cells, create=True)
        chunk = layer.chunks[refs.chunk_keys[0]]
        chunk.set_vectors(refs.slots[0], v[refs.groups[0]])
    coded = next(iter(layers["int8"]))
    assert coded.direction.dtype == np.int8 and coded.code_scale is not None
    got = layers["int8"].gather()["direction"]
    assert got.dtype == np.float32
    # Unit vectors of 384: components ~0.05, the largest ~0.15, half a step 6e-4.
    assert np.abs(got - v).max() < 1e-3
    per_cell = {d: layer.nbytes() - 64 * 4 for d, layer in layers.items()}  # less the lookup
    assert per_cell["float16"] - per_cell["int8"] == 64 * (384 - 4)


def _fleets(frames=6):
    out = {}
    for dtype in ("float16", "int8"):
        config = small_config().replace(fusion={"embedding_dtype": dtype},
                                        promotion={"min_confidence": 0.0,
                                                   "min_coherence": 0.0})
        fleet = FleetMap(config, DIM)
        rng = np.random.default_rng(4)
        for i in range(frames):
            depth, intrinsics, pose, emb, layout = random_frame(rng, config, DIM)
            fleet.integrate("a", float(i), depth, intrinsics, pose, emb, layout)
        out[dtype] = fleet
    return out


def test_int8_fuses_and_scores_as_float16_within_its_rounding():
    fleets = _fleets()
    rng = np.random.default_rng(5)
    for _ in range(5):
        q = rng.normal(size=DIM)
        a, b = (fleets[d].scores(q, "stm") for d in ("float16", "int8"))
        np.testing.assert_array_equal(a.cells, b.cells)
        assert np.abs(a.cosine - b.cosine).max() < 0.02
        assert np.abs(a.heat - b.heat).max() < 0.02


def test_int8_maps_round_trip_through_the_store(tmp_path):
    fleet = _fleets()["int8"]
    path = tmp_path / "map.sqlite"
    with MapStore(path, fleet.config, DIM, "m") as store:
        store.commit(*snapshot_dirty(fleet))
    restored = FleetMap(fleet.config, DIM)
    with MapStore(path, fleet.config, DIM, "m") as store:
        assert store.load_into(restored) > 0
    for memory in ("stm", "ltm"):
        a = getattr(fleet.rovers["a"], memory)
        b = getattr(restored.rovers["a"], memory)
        assert a.chunks.keys() == b.chunks.keys()
        for key, chunk in a.chunks.items():
            other = b.chunks[key]
            np.testing.assert_array_equal(chunk.direction[:chunk.size],
                                          other.direction[:other.size])
            np.testing.assert_array_equal(chunk.code_scale[:chunk.size],
                                          other.code_scale[:other.size])
    q = np.random.default_rng(1).normal(size=DIM)
    a, b = fleet.scores(q, "stm"), restored.scores(q, "stm")
    order_a, order_b = np.lexsort(a.cells.T), np.lexsort(b.cells.T)
    np.testing.assert_array_equal(a.cells[order_a], b.cells[order_b])
    np.testing.assert_array_equal(a.cosine[order_a], b.cosine[order_b])


def test_pass_without_cache_matches_pass_with_cache_on_int8():
    fleet = _fleets()["int8"]
    placed = fleet.placed_layers("stm")
    q = np.random.default_rng(2).normal(size=(3, DIM))
    plain = scoring.score_layers_many(placed, q, fleet.last_update_s, fleet.config)
    cached = scoring.score_layers_many(placed, q, fleet.last_update_s, fleet.config,
                                       cache=scoring.ScoringCache())
    for a, b in zip(plain, cached, strict=True):
        np.testing.assert_array_equal(a.rank, b.rank)
