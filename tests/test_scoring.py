"""Queries: cosine, H = s * coh, targets, heatmaps, and exact composition of layers."""

import math

import numpy as np
import pytest

from crossmaps.services.mapper import scoring
from crossmaps.services.mapper.cells import CellLayer
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import se2_matrix

RAW = MappingConfig().replace(promotion={"coherence_floor": 0.0, "coherence_power": 1.0},
                              fusion={"embedding_dtype": "float32"},
                              query={"target_contrast_quantile": None})


def _layer(cells, s_vectors, weights, coh_weights, masks=None, dim=3):
    layer = CellLayer(dim, 0.1, 8, "float32")
    refs = layer.locate(np.asarray(cells, np.int64), create=True)
    s_vectors = np.asarray(s_vectors, float)
    for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
        chunk = layer.chunks[key]
        for m, slot in zip(members, slots, strict=True):
            norm = np.linalg.norm(s_vectors[m])
            chunk.direction[slot] = s_vectors[m] / norm
            chunk.s_norm[slot] = norm
            chunk.weight[slot] = weights[m]
            chunk.coherence_weight[slot] = coh_weights[m]
            chunk.viewpoints[slot] = 0b11 if masks is None else masks[m]
    return layer


def test_heat_is_cosine_times_coherence():
    # S = (0.6, 0.8, 0) * 0.5 -> e_C = (0.6, 0.8, 0), coherence = 0.5 / 1.0
    layer = _layer([[0, 0]], [[0.3, 0.4, 0.0]], [1.0], [1.0])
    scores = scoring.score_layers([scoring.PlacedLayer(layer, np.eye(4), False)],
                                  np.array([2.0, 0.0, 0.0]), 0.0, RAW)
    assert scores.cosine[0] == pytest.approx(0.6)
    assert scores.coherence[0] == pytest.approx(0.5)
    assert scores.heat[0] == pytest.approx(0.3)
    # rank = max(0, s) * coh * confidence; confidence = (1 - e^(-1/2)) * (1 + 0.7 * 2 / 8)
    conf = (1 - math.exp(-0.5)) * 1.175
    assert scores.confidence[0] == pytest.approx(conf)
    assert scores.rank[0] == pytest.approx(0.3 * conf)


def test_overlapping_layers_compose_exactly():
    a = _layer([[0, 0], [5, 5]], [[1.0, 0, 0], [0, 1.0, 0]], [2.0, 1.0], [2.0, 1.0])
    b = _layer([[0, 0]], [[0.0, 1.0, 0]], [1.0], [1.5])
    placed = [scoring.PlacedLayer(a, np.eye(4), False), scoring.PlacedLayer(b, np.eye(4), False)]
    q = np.array([1.0, 0.0, 0.0])
    scores = scoring.score_layers(placed, q, 0.0, RAW)
    row = np.flatnonzero((scores.cells == [0, 0]).all(axis=1))[0]
    s_sum = np.array([1.0, 1.0, 0.0])
    assert scores.cosine[row] == pytest.approx(1 / math.sqrt(2))
    assert scores.coherence[row] == pytest.approx(np.linalg.norm(s_sum) / 3.5)
    assert len(scores) == 2


def test_placed_layer_moves_with_its_transform():
    layer = _layer([[10, 0]], [[1.0, 0, 0]], [5.0], [5.0])  # centre (1.05, 0.05)
    pose = se2_matrix(1.0, 0.0, math.radians(90))
    scores = scoring.score_layers([scoring.PlacedLayer(layer, pose, False)],
                                  np.array([1.0, 0, 0]), 0.0, RAW)
    target = scoring.top_targets(scores, 1, 0.5, "ltm")[0]
    # rotate (1.05, 0.05) by 90 deg -> (-0.05, 1.05), then + (1, 0) -> (0.95, 1.05)
    assert (target.x_m, target.y_m) == (pytest.approx(0.95), pytest.approx(1.05))


def test_targets_are_distinct_places():
    cells = [[0, 0], [1, 0], [20, 0], [40, 0]]
    s = [[1, 0, 0], [0.99, 0.14, 0], [0.9, 0.43, 0], [0.1, 0.99, 0]]
    layer = _layer(cells, s, [5.0] * 4, [5.0] * 4)
    scores = scoring.score_layers([scoring.PlacedLayer(layer, np.eye(4), False)],
                                  np.array([1.0, 0, 0]), 0.0, RAW)
    targets = scoring.top_targets(scores, 3, 0.5, "stm")
    xs = [round(t.x_m, 2) for t in targets]
    assert xs == [0.05, 2.05, 4.05]  # (1, 0) is 0.1 m from the best: suppressed
    assert all(t.memory == "stm" for t in targets)
    assert targets[0].score >= targets[1].score


def test_heatmap_raster_and_region():
    layer = _layer([[2, 3], [4, 3]], [[1, 0, 0], [0, 1, 0]], [1.0, 1.0], [1.0, 1.0])
    scores = scoring.score_layers([scoring.PlacedLayer(layer, np.eye(4), False)],
                                  np.array([1.0, 0, 0]), 0.0, RAW)
    hm = scoring.heatmap(scores)
    assert (hm.width, hm.height) == (3, 1)
    assert hm.origin_m == (pytest.approx(0.2), pytest.approx(0.3))
    assert hm.values[0, 0] == pytest.approx(1.0)
    assert math.isnan(hm.values[0, 1])
    assert hm.values[0, 2] == pytest.approx(0.0)
    only_left = scoring.restrict(scores, (0.0, 0.0, 0.3, 1.0))
    assert only_left.cells.tolist() == [[2, 3]]


def test_fused_memory_takes_the_better_rank():
    stm = _layer([[0, 0], [1, 1]], [[1, 0, 0], [0, 1, 0]], [1.0, 1.0], [1.0, 1.0])
    ltm = _layer([[0, 0]], [[0, 1, 0]], [5.0], [5.0])
    q = np.array([1.0, 0, 0])
    s = scoring.score_layers([scoring.PlacedLayer(stm, np.eye(4), False)], q, 0.0, RAW)
    lt = scoring.score_layers([scoring.PlacedLayer(ltm, np.eye(4), False)], q, 0.0, RAW)
    fused = scoring.fuse_memories(s, lt)
    assert len(fused) == 2
    row = np.flatnonzero((fused.cells == [0, 0]).all(axis=1))[0]
    assert fused.cosine[row] == pytest.approx(1.0)  # STM's view of (0, 0) ranks higher


def test_query_width_must_match():
    layer = _layer([[0, 0]], [[1.0, 0, 0]], [1.0], [1.0])
    with pytest.raises(ValueError, match="width"):
        scoring.score_layers([scoring.PlacedLayer(layer, np.eye(4), False)], np.ones(4), 0.0, RAW)
    with pytest.raises(ValueError):
        scoring.unit_query(np.zeros(3))


def test_targets_rank_against_the_maps_background():
    # Many confident background cells at cosine 0.6 and one less certain object cell at 0.9:
    # ranked by raw cosine the background wins; against the median (0.6) the object does.
    cells = [[i, 0] for i in range(20)] + [[40, 0]]
    s = [[12.0, 16.0, 0]] * 20 + [[0.72, 0.3487, 0]]  # coherence 1 everywhere
    layer = _layer(cells, s, [20.0] * 20 + [0.8], [20.0] * 20 + [0.8])
    placed = [scoring.PlacedLayer(layer, np.eye(4), False)]
    q = np.array([1.0, 0, 0])
    raw = scoring.top_targets(scoring.score_layers(placed, q, 0.0, RAW), 1, 0.5, "stm")[0]
    contrast = RAW.replace(query={"target_contrast_quantile": 0.5})
    best = scoring.top_targets(scoring.score_layers(placed, q, 0.0, contrast), 1, 0.5, "stm")[0]
    assert raw.x_m < 2.1
    assert best.x_m == pytest.approx(4.05)
