"""Queries: cosine, H = s * coh, targets, heatmaps, and exact composition of layers."""

import math
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest
import torch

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


def test_a_pass_leaves_no_cells_cached_on_the_chunks():
    """The chunk parts keep their own int32 copy of the cells; the chunks' int64 cache (16
    bytes a cell) is left as the pass found it, and the cells come out int64."""
    a = _layer([[0, 0], [5, 5], [-3, 9]], np.eye(3), [2.0, 1.0, 1.0], [2.0, 1.0, 1.0])
    b = _layer([[0, 0]], [[0.0, 1.0, 0]], [1.0], [1.5])
    chunk = next(iter(b))
    cached = chunk.cells()
    for placed in ([scoring.PlacedLayer(a, np.eye(4), False)],
                   [scoring.PlacedLayer(a, np.eye(4), False),
                    scoring.PlacedLayer(b, se2_matrix(0.2, 0.0, 0.3), False)]):
        scores = scoring.score_layers(placed, np.array([1.0, 0.0, 0.0]), 0.0, RAW)
        assert scores.cells.dtype == np.int64
        assert all(c._cells is None for c in a)
        assert chunk._cells is cached
    got = np.concatenate([c.cells(keep=False) for c in a])
    assert sorted(got.tolist()) == [[-3, 9], [0, 0], [5, 5]]
    assert all(c._cells is None for c in a)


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


def _greedy_targets(scores, k, separation_m):
    """The plain greedy: candidates best rank first (ties by cell), each kept unless a kept
    one lies within `separation_m`, down to the first rank <= 0: (x, y) of the kept."""
    order = np.lexsort((scores.cells[:, 1], scores.cells[:, 0], -scores.rank))
    order = order[:scoring.candidate_count(k)]
    centres = scoring.cell_centre(scores.cells[order], scores.resolution_m)
    kept = []
    for i in range(order.size):
        if scores.rank[order[i]] <= 0 or len(kept) == k:
            break
        if all(math.hypot(*(centres[i] - centres[j])) >= separation_m for j in kept):
            kept.append(i)
    return [tuple(centres[i]) for i in kept]


@pytest.mark.parametrize("seed", range(6))
def test_targets_are_the_plain_greedys(seed):
    """`top_targets` (one vector step per target) picks what the plain greedy picks, on
    crowded ranks with zeros and ties: the same places in the same order."""
    rng = np.random.default_rng(seed)
    cells = np.unique(rng.integers(0, 40, (900, 2)), axis=0)
    rank = np.round(rng.uniform(-0.2, 1.0, cells.shape[0]), 2).astype(np.float32)
    rank[rank < 0] = 0.0
    z = np.zeros(cells.shape[0], np.float32)
    scores = scoring.CellScores(cells=cells, cosine=z, coherence=z, confidence=z, heat=rank,
                                rank=rank, resolution_m=0.1)
    for k in (1, 3, 8, 40):
        for separation in (0.05, 0.5, 1.3):
            got = [(t.x_m, t.y_m) for t in scoring.top_targets(scores, k, separation, "stm")]
            assert got == _greedy_targets(scores, k, separation)
            assert 0 < len(got) <= k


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


def test_a_batch_fuses_the_memories_as_each_query_alone():
    """`fuse_memories_many` (cells matched once per batch) against `fuse_memories` per query,
    bit for bit: overlapping and lone cells, ties (STM wins) and NaN ranks."""
    rng = np.random.default_rng(4)
    stm_cells = np.unique(rng.integers(-20, 20, (300, 2)), axis=0)
    ltm_cells = np.unique(rng.integers(-10, 30, (200, 2)), axis=0)

    def scores(cells, rank):
        n = len(cells)
        return scoring.CellScores(cells=cells, cosine=rng.random(n, np.float32),
                                  coherence=rng.random(n, np.float32),
                                  confidence=rng.random(n, np.float32),
                                  heat=rng.random(n, np.float32), rank=rank, resolution_m=0.1)

    stm, ltm = [], []
    for q in range(6):
        a = rng.integers(0, 4, len(stm_cells)).astype(np.float32)  # many ties
        b = rng.integers(0, 4, len(ltm_cells)).astype(np.float32)
        if q % 2:
            a[rng.random(a.size) < 0.1] = np.nan
            b[rng.random(b.size) < 0.1] = np.nan
        stm.append(scores(stm_cells, a))
        ltm.append(scores(ltm_cells, b))
    many = scoring.fuse_memories_many(stm, ltm)
    # One cells array for the batch (a region's mask of it is found once for all queries).
    assert all(got.cells is many[0].cells for got in many)
    for got, s, m in zip(many, stm, ltm, strict=True):
        want = scoring.fuse_memories(s, m)
        assert np.array_equal(got.cells, want.cells)
        for field in ("cosine", "coherence", "confidence", "heat", "rank"):
            assert np.array_equal(getattr(got, field), getattr(want, field), equal_nan=True)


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


def _random_layer(rng, n, dim, dtype, spread, stamp_max_s=0.0):
    layer = CellLayer(dim, 0.1, 8, dtype)
    cells = np.unique(rng.integers(-spread, spread, (n, 2)), axis=0)
    refs = layer.locate(cells, create=True)
    for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
        chunk = layer.chunks[key]
        v = rng.normal(size=(members.size, dim))
        chunk.set_vectors(slots, v / np.linalg.norm(v, axis=1, keepdims=True))
        chunk.s_norm[slots] = rng.uniform(0.1, 5.0, members.size)
        chunk.weight[slots] = rng.uniform(0.0, 10.0, members.size)
        chunk.coherence_weight[slots] = chunk.s_norm[slots] * rng.uniform(1.0, 3.0, members.size)
        chunk.viewpoints[slots] = rng.integers(0, 256, members.size)
        chunk.last_seen_s[slots] = rng.uniform(0.0, stamp_max_s, members.size)
    return layer


def _fleet_of_layers(rng, dtype, decays, dim=16):
    """Four overlapping layers, three of them rotated: many cells are seen by several entries."""
    poses = [np.eye(4), se2_matrix(0.2, -0.1, math.radians(30)),
             se2_matrix(-0.3, 0.2, math.radians(90)), se2_matrix(0.05, 0.05, math.radians(200))]
    return [scoring.PlacedLayer(_random_layer(rng, 300, dim, dtype, 12, 20.0), pose, decays)
            for pose in poses]


def _dense_sums(placed, config, now, decays):
    """Per map cell, S = sum of s_norm * direction (decayed to `now` where the layers decay)
    over every layer's entries that land there, in float64; and how many entries do."""
    sums: dict[tuple[int, int], np.ndarray] = {}
    depth: dict[tuple[int, int], int] = {}
    for p in placed:
        for chunk in p.layer:
            n = chunk.size
            lam = np.exp(-math.log(2) * (now - chunk.last_seen_s[:n])
                         / config.fusion.stm_half_life_s) if decays else np.ones(n)
            s = chunk.vectors(slice(0, n)).astype(np.float64) * (chunk.s_norm[:n] * lam)[:, None]
            cells = scoring.place_cells(chunk.cells(), 0.1, p.map_T_layer)
            for cell, vec in zip(map(tuple, cells), s, strict=True):
                sums[cell] = sums.get(cell, 0.0) + vec
                depth[cell] = depth.get(cell, 0) + 1
    return sums, depth


def _dense_case(seed, dtype, decays):
    """Four overlapping random layers at 25 s, and their dense sums (`_dense_sums`)."""
    rng = np.random.default_rng(seed)
    placed = _fleet_of_layers(rng, dtype, decays)
    config = RAW.replace(fusion={"embedding_dtype": dtype, "stm_min_weight": 0.0})
    now = 25.0
    return rng, placed, config, now, *_dense_sums(placed, config, now, decays)


@pytest.mark.parametrize("dtype", ["float16", "float32", "int8"])
@pytest.mark.parametrize("decays", [False, True])
def test_cell_directions_are_the_dense_sums_directions(dtype, decays):
    # A target's direction (what the query service contrasts with its phrases) is the
    # composed S / |S| of its cell, overlaps and decay included; zero off the map.
    _, placed, config, now, sums, depth = _dense_case(8, dtype, decays)
    deep = [c for c, n in depth.items() if n > 1][:5]
    cells = np.array([*deep, *list(sums)[:5], (1000, 1000)], np.int64)
    got = scoring.cell_directions(placed, cells, now, config, 16)
    want = np.array([sums[tuple(c)] / np.linalg.norm(sums[tuple(c)]) for c in cells[:-1]])
    tolerance = {"float16": 2e-3, "float32": 1e-5, "int8": 2e-3}[dtype]  # int8: of the decoded
    assert np.allclose(got[:-1], want, atol=tolerance)
    assert not got[-1].any()


@pytest.mark.parametrize("dtype", ["float16", "float32"])
@pytest.mark.parametrize("decays", [False, True])
def test_overlaps_compose_as_the_dense_sum(dtype, decays):
    # Ground truth: per map cell, S = sum of s_norm * direction over every layer's entries
    # that land there, in float64; cosine = q . S / |S|.
    rng, placed, config, now, sums, depth = _dense_case(7, dtype, decays)
    q = rng.normal(size=16)
    scores = scoring.score_layers(placed, q, now, config)
    assert len(scores) == len(sums)
    assert max(depth.values()) > 2, "the layers must overlap three deep somewhere"
    unit = q / np.linalg.norm(q)
    expected = np.array([unit @ sums[tuple(c)] / np.linalg.norm(sums[tuple(c)])
                         for c in scores.cells])
    tolerance = {"float16": 2e-3, "float32": 1e-5, "int8": 2e-3}[dtype]  # int8: of the decoded
    assert np.allclose(scores.cosine, expected, atol=tolerance)
    batch = scoring.score_layers_many(placed, np.stack([q] * scoring.GEMM_MIN_QUERIES), now,
                                      config)
    assert np.allclose(batch[-1].cosine, expected, atol=tolerance), "the batched products too"


@pytest.fixture
def torch_on_one_thread() -> Iterator[None]:
    """This thread's torch on one thread, as a pass pool's are (`scoring.pass_pool`): a matrix
    product's last bits depend on how many threads it runs on."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.mark.parametrize("dtype", ["float16", "float32"])
def test_a_batch_scores_as_its_queries_do_alone(dtype, torch_on_one_thread):
    rng = np.random.default_rng(3)
    placed = _fleet_of_layers(rng, dtype, decays=True)
    config = MappingConfig().replace(fusion={"embedding_dtype": dtype})
    queries = rng.normal(size=(scoring.GEMM_MIN_QUERIES + 2, 16))
    batch = scoring.score_layers_many(placed, queries, 25.0, config)
    with scoring.pass_pool(2, "test-pass") as pool:
        parallel = scoring.score_layers_many(placed, queries, 25.0, config, pool)
    # Batched products are rounded to the storage dtype as a single query's are: at most one
    # float16 step apart.
    tolerance = 1e-3 if dtype == "float16" else 1e-6
    for q, together, threaded in zip(queries, batch, parallel, strict=True):
        alone = scoring.score_layers(placed, q, 25.0, config)
        assert np.array_equal(alone.cells, together.cells)
        assert np.array_equal(alone.coherence, together.coherence)
        assert np.array_equal(alone.confidence, together.confidence)
        assert np.allclose(alone.cosine, together.cosine, atol=tolerance)
        assert np.allclose(alone.rank, together.rank, atol=tolerance)
        assert ([(t.x_m, t.y_m) for t in scoring.top_targets(alone, 5, 0.5, "ltm")]
                == [(t.x_m, t.y_m) for t in scoring.top_targets(together, 5, 0.5, "ltm")])
        for field in ("cells", "cosine", "coherence", "confidence", "heat", "rank"):
            assert np.array_equal(getattr(together, field), getattr(threaded, field)), field


def _places(targets: list[scoring.Target]) -> list[tuple[float, float]]:
    return [(t.x_m, t.y_m) for t in targets]


def test_targets_among_a_batchs_candidates_are_a_lone_querys():
    # The mapper finds a batch's candidates in one top-k, for the largest top_k it was asked:
    # every query's targets, whatever its own k, must be those of the query scored alone.
    rng = np.random.default_rng(4)
    placed = _fleet_of_layers(rng, "float32", decays=False)
    config = MappingConfig().replace(fusion={"embedding_dtype": "float32"})
    queries = rng.normal(size=(6, 16))
    count = scoring.candidate_count(5)
    batch = scoring.score_layers_many(placed, queries, 25.0, config, candidates=count)
    assert len(batch[0]) > count, "the map must hold more cells than the candidates"
    for q, together in zip(queries, batch, strict=True):
        assert together.candidates is not None and together.candidates.size == count
        assert np.unique(together.candidates).size == count
        assert np.array_equal(np.sort(together.rank[together.candidates]),
                              np.sort(together.rank)[-count:]), "the best-ranked cells"
        alone = scoring.score_layers(placed, q, 25.0, config)
        assert alone.candidates is None
        for k in (1, 2, 5):  # batched products may differ in the last float32 digit
            assert (_places(scoring.top_targets(together, k, 0.5, "ltm"))
                    == _places(scoring.top_targets(alone, k, 0.5, "ltm"))), k
    small = scoring.with_candidates(batch, scoring.candidate_count(1))
    assert all(s.candidates.size == scoring.candidate_count(1) for s in small)
    for together in small:  # too few for k = 5: that query finds its own
        assert (scoring.top_targets(together, 5, 0.5, "ltm")
                == scoring.top_targets(replace(together, candidates=None), 5, 0.5, "ltm"))


def test_kth_smallest_is_exact():
    rng = np.random.default_rng(5)
    n = scoring.KTH_SAMPLE * 20
    arrays = {
        "normal": rng.normal(size=n),
        "ties": np.round(rng.normal(size=n), 1),
        "sorted": np.sort(rng.normal(size=n)),
        "periodic": np.tile(rng.normal(size=7), n // 7 + 1)[:n],  # fools a strided sample
        "small": rng.normal(size=100),
    }
    with_nan = rng.normal(size=n)
    with_nan[rng.integers(0, n, n // 10)] = np.nan
    arrays["nan"] = with_nan
    for name, values in arrays.items():
        for k in (0, values.size // 2, values.size - 1, int(rng.integers(0, values.size))):
            expected = np.partition(values, k)[k]
            found = scoring.kth_smallest(values, k)
            assert found == expected or (np.isnan(found) and np.isnan(expected)), (name, k)


def test_a_nan_rank_displaces_no_candidate():
    # 400 cells by falling rank, all within the separation of the best but the 320th: the
    # 320 candidates of k = 5 reach it, so it is the second target. A NaN rank elsewhere (a
    # corrupt vector) must not take its place among the candidates.
    n = 400
    cells = np.stack([np.arange(n) % 3, np.zeros(n, np.int64)], axis=1).astype(np.int64)
    cells[319] = [100, 0]
    rank = np.linspace(1.0, 0.1, n)
    rank[350] = np.nan
    ones = np.ones(n)
    scores = scoring.CellScores(cells=cells, cosine=ones, coherence=ones, confidence=ones,
                                heat=rank, rank=rank, resolution_m=0.1)
    targets = scoring.top_targets(scores, 5, 0.5, "ltm")
    assert [round(t.x_m, 2) for t in targets] == [0.05, 10.05]
    found = scoring.with_candidates([scores], scoring.candidate_count(5))[0]
    assert np.isnan(found.rank[found.candidates]).any(), "top-k puts the NaN first"
    assert scoring.top_targets(found, 5, 0.5, "ltm") == targets


@pytest.mark.parametrize("decays", [True, False])
def test_a_cached_pass_scores_as_a_fresh_one_after_every_change(decays):
    # A pass with the cache must score as a pass without it, however the map changed since the
    # cache's last pass: vectors rewritten, a layer moved, a layer gone, time gone by.
    rng = np.random.default_rng(11)
    placed = _fleet_of_layers(rng, "float16", decays=decays)
    config = RAW.replace(fusion={"embedding_dtype": "float16", "stm_min_weight": 0.0})
    q = rng.normal(size=16)
    cache = scoring.ScoringCache()
    cosines = cache.cosines

    def agree(layers: list[scoring.PlacedLayer], now_s: float = 25.0) -> None:
        fresh = scoring.score_layers(layers, q, now_s, config)
        cached = scoring.score_layers_many(layers, q[None, :], now_s, config, cache=cache)[0]
        assert np.array_equal(fresh.cells, cached.cells)
        for field in ("cosine", "coherence", "confidence", "rank"):
            assert np.array_equal(getattr(fresh, field), getattr(cached, field)), field

    agree(placed)
    assert cache.reused == 0
    assert cosines.hits == 0 and cosines.misses == len(cosines) > 0
    agree(placed)
    assert cache.reused == 1, "an unchanged map reuses the state"
    agree(placed, now_s=26.0)
    assert cache.reused == (1 if decays else 2), "decayed layers at another time do not"
    assert cosines.misses == len(cosines), "but every cosine is reused"
    # New vectors for 5 cells of one layer: only their pairs are computed again, not those of
    # the rest of their chunk (22 pairs here), as a cell holds at most 5 entries here.
    layer = placed[1].layer
    block = layer.block(next(iter(layer)).cells()[:5], 0.0)
    v = rng.normal(size=(len(block), 16))
    block.write({"direction": (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)})
    misses = cosines.misses
    agree(placed, now_s=26.0)
    assert misses < cosines.misses <= misses + 5 * 4
    moved = [placed[0], scoring.PlacedLayer(layer, se2_matrix(1.0, 0.3, 0.4), True), *placed[2:]]
    agree(moved)
    agree(placed[:2])
    alone = scoring.ScoringCache()
    scoring.score_layers_many(placed[:2], q[None, :], 25.0, config, cache=alone)
    assert len(cosines) == len(alone.cosines), "the pairs of layers that left are dropped"
    # What `prepare` computed is what the next pass uses.
    cache.prepare(placed, 30.0, config)
    reused = cache.reused
    agree(placed, now_s=30.0)
    assert cache.reused == reused + 1


def test_a_question_asked_again_is_multiplied_only_with_the_chunks_that_changed():
    rng = np.random.default_rng(13)
    placed = _fleet_of_layers(rng, "float16", decays=False)
    config = RAW.replace(fusion={"embedding_dtype": "float16"})
    queries = rng.normal(size=(scoring.GEMM_MIN_QUERIES + 1, 16))
    cache = scoring.ScoringCache()
    dots = cache.dots
    chunks = sum(1 for p in placed for chunk in p.layer if chunk.size)
    asked = len(queries) * chunks

    def same(a: list[scoring.CellScores], b: list[scoring.CellScores]) -> bool:
        return all(np.array_equal(x.cells, y.cells) and np.array_equal(x.cosine, y.cosine)
                   and np.array_equal(x.rank, y.rank) for x, y in zip(a, b, strict=True))

    first = scoring.score_layers_many(placed, queries, 25.0, config, cache=cache)
    assert (dots.hits, dots.misses, len(dots)) == (0, asked, len(queries))
    assert same(first, scoring.score_layers_many(placed, queries, 25.0, config, cache=cache))
    assert (dots.hits, dots.misses) == (asked, asked), "an unchanged map computes no product"
    # New vectors in one chunk: its products alone are computed again.
    layer = placed[1].layer
    block = layer.block(next(iter(layer)).cells()[:5], 0.0)
    v = rng.normal(size=(len(block), 16))
    block.write({"direction": (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)})
    changed = scoring.score_layers_many(placed, queries, 25.0, config, cache=cache)
    assert dots.misses == asked + len(queries)
    assert same(changed, scoring.score_layers_many(placed, queries, 25.0, config))
    # A known question beside a new one: the new one is computed with every chunk, and each
    # scores as it does alone (to one float16 step: the known one's products came from a
    # batch).
    new = rng.normal(size=16)
    misses = dots.misses
    mixed = scoring.score_layers_many(placed, np.stack([queries[0], new]), 25.0, config,
                                      cache=cache)
    assert dots.misses == misses + chunks
    for q, scores in zip([queries[0], new], mixed, strict=True):
        alone = scoring.score_layers(placed, q, 25.0, config)
        assert np.allclose(alone.cosine, scores.cosine, atol=1e-3)


def test_the_dot_cache_keeps_the_latest_questions_within_its_budget():
    rng = np.random.default_rng(17)
    placed = _fleet_of_layers(rng, "float32", decays=False)
    config = RAW
    slots = sum(chunk.size for p in placed for chunk in p.layer)
    cache = scoring.ScoringCache()
    cache.dots.budget_bytes = 2 * slots * 4  # two questions' products
    a, b, c = rng.normal(size=(3, 16))
    for q in (a, b, c):
        scoring.score_layers_many(placed, q[None, :], 25.0, config, cache=cache)
    assert len(cache.dots) == 2 and cache.dots.nbytes <= cache.dots.budget_bytes
    hits = cache.dots.hits
    scoring.score_layers_many(placed, c[None, :], 25.0, config, cache=cache)
    assert cache.dots.hits > hits, "the latest question is kept"
    hits = cache.dots.hits
    scoring.score_layers_many(placed, a[None, :], 25.0, config, cache=cache)
    assert cache.dots.hits == hits, "the oldest one left"


def _dense_state(placed, now, config):
    """Per map cell, in float64 and by plain loops over every slot: the composed |S|, W and
    coherence weight (decayed to `now`, entries below the weight threshold left out) and
    the mask: what the composition must give."""
    fusion = config.fusion
    any_decays = any(p.decays for p in placed)
    cells: dict[tuple[int, int], dict] = {}
    for p in placed:
        for chunk in p.layer:
            n = chunk.size
            lam = (np.exp(-math.log(2) * np.maximum(now - chunk.last_seen_s[:n], 0.0)
                          / fusion.stm_half_life_s) if p.decays else np.ones(n))
            mapped = scoring.place_cells(chunk.cells(), 0.1, p.map_T_layer)
            shift = scoring.bin_shift(p.map_T_layer, fusion.viewpoint_bins)
            for k in range(n):
                weight = chunk.weight[k] * lam[k]
                if not (weight >= (fusion.stm_min_weight if any_decays else 0.0)
                        and chunk.s_norm[k] > 0):
                    continue
                cell = cells.setdefault(tuple(mapped[k]), {"s": 0.0, "w": 0.0, "c": 0.0, "m": 0})
                cell["s"] = cell["s"] + chunk.direction[k].astype(np.float64) * chunk.s_norm[k] \
                    * lam[k]
                cell["w"] += weight
                cell["c"] += chunk.coherence_weight[k] * lam[k]
                cell["m"] |= int(scoring.rules.rotate_mask(chunk.viewpoints[k:k + 1], shift,
                                                           fusion.viewpoint_bins)[0])
    return cells


@pytest.mark.parametrize("decays", [True, False])
def test_the_kept_state_composes_as_the_dense_sums_and_as_a_fresh_pass_after_each_change(decays):
    """Issue 19 item 2: the state is updated for what changed only. Through a run of changes
    (vectors written, a layer moved, a layer added and one gone, time going by past entries'
    weight threshold and past a reference time), the cached pass scores exactly as a fresh one
    and composes coherence and confidence as the dense float64 sums do; and it recomposes
    only the map chunks where something changed."""
    rng = np.random.default_rng(23)
    config = MappingConfig().replace(fusion={"embedding_dtype": "float32",
                                             "stm_min_weight": 0.5, "stm_half_life_s": 2.0})
    placed = _fleet_of_layers(rng, "float32", decays=decays)
    q = rng.normal(size=16)
    cache = scoring.ScoringCache()

    def check(layers, now):
        cached = scoring.score_layers_many(layers, q[None, :], now, config, cache=cache)[0]
        fresh = scoring.score_layers(layers, q, now, config)
        for field in ("cells", "cosine", "coherence", "confidence", "rank"):
            assert np.array_equal(getattr(cached, field), getattr(fresh, field)), field
        dense = _dense_state(layers, now, config)
        assert {tuple(c) for c in cached.cells.tolist()} == set(dense)
        expected_coh = np.array([min(1.0, np.linalg.norm(dense[tuple(c)]["s"])
                                     / dense[tuple(c)]["c"]) for c in cached.cells.tolist()])
        weights = np.array([dense[tuple(c)]["w"] for c in cached.cells.tolist()])
        masks = np.array([dense[tuple(c)]["m"] for c in cached.cells.tolist()], np.uint8)
        np.testing.assert_allclose(cached.coherence, expected_coh, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(cached.confidence,
                                   scoring.rules.cell_confidence(weights, masks, config.fusion),
                                   rtol=1e-5, atol=1e-6)

    check(placed, 21.0)
    first = cache.map_chunks_composed
    check(placed, 21.0)
    assert cache.reused == 1 and cache.map_chunks_composed == first
    # Five cells of one layer rewritten: the map chunks their entries land in, and no other.
    layer = placed[1].layer
    chunk = next(iter(layer))
    block = layer.block(chunk.cells()[:5], 0.0)
    v = rng.normal(size=(len(block), 16))
    block.write({"direction": (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)})
    before = cache.map_chunks_composed
    check(placed, 21.0)
    touched = np.unique(scoring.pack_cells(np.floor_divide(
        scoring.place_cells(chunk.cells(), 0.1, placed[1].map_T_layer), 8)))
    assert 0 < cache.map_chunks_composed - before <= touched.size
    # Time moves on: entries fall below the weight threshold (decaying layers only).
    before = cache.map_chunks_composed
    check(placed, 22.5)
    assert (cache.map_chunks_composed > before) == decays
    for now in (23.0, 27.5, 200.0):  # and past the reference time (64 half-lives: 128 s)
        check(placed, now)
    moved = [placed[0], scoring.PlacedLayer(layer, se2_matrix(1.0, 0.3, 0.4), decays),
             *placed[2:]]
    check(moved, 23.0)
    extra = scoring.PlacedLayer(_random_layer(rng, 200, 16, "float32", 12, 22.0),
                                se2_matrix(0.3, 0.1, 1.0), decays)
    check([*moved, extra], 23.0)
    check([moved[0], extra], 23.0)
    check(placed[:1], 23.0)  # one unturned layer: the single-layer state
    check(placed, 23.0)  # and back


def _assert_states_equal(kept, fresh):
    """Two `_CellState`s hold the same arrays, bit for bit (the merge's steps too)."""
    for name in ("cells", "s_norm", "weight", "mask"):  # the coherence weights: `coherence`
        assert np.array_equal(kept.cells[name], fresh.cells[name]), name
    for name in ("scale", "alive", "columns", "norm", "coherence", "confidence", "rank_weight"):
        a, b = getattr(kept, name), getattr(fresh, name)
        assert (a is None) == (b is None) and (a is None or np.array_equal(a, b)), name
    assert kept.everywhere_positive == fresh.everywhere_positive
    assert (kept.merge is None) == (fresh.merge is None)
    if kept.merge is not None:
        assert np.array_equal(kept.merge.first, fresh.merge.first)
        assert len(kept.merge.steps) == len(fresh.merge.steps)
        for (at, into), (at2, into2) in zip(kept.merge.steps, fresh.merge.steps, strict=True):
            assert np.array_equal(at, at2) and np.array_equal(into, into2)
    assert (kept.layout is None) == (fresh.layout is None)
    for name in ("cell_bounds", "entry_bounds", "entry_cell", "position"):
        if kept.layout is not None:
            assert np.array_equal(getattr(kept.layout, name), getattr(fresh.layout, name)), name


@pytest.mark.parametrize("decays", [True, False])
def test_a_frame_recomposes_only_the_tiles_its_cells_land_in(decays):
    """A write of a few cells of a big storage chunk recomposes the tiles (TILE_CELLS) those
    cells land in, not the chunk's whole footprint; and the kept state, patched so through
    writes, new cells, time going by and a cell whose records change in place (touched), is
    the state a fresh cache composes, array for array."""
    rng = np.random.default_rng(5)
    config = MappingConfig().replace(fusion={"embedding_dtype": "float32", "chunk_cells": 32,
                                             "stm_min_weight": 0.5, "stm_half_life_s": 2.0})
    poses = [np.eye(4), se2_matrix(0.3, -0.2, math.radians(25)), se2_matrix(-0.1, 0.4, 2.0)]
    placed = []
    for pose in poses:
        layer = CellLayer(16, 0.1, 32, "float32")
        cells = np.unique(rng.integers(-30, 30, (2500, 2)), axis=0)
        block = layer.block(cells, 0.0)
        v = rng.normal(size=(len(block), 16))
        block.write({"direction": (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(
            np.float32), "s_norm": rng.uniform(0.1, 5.0, len(block)).astype(np.float32),
            "weight": rng.uniform(0.0, 10.0, len(block)).astype(np.float32),
            "coherence_weight": rng.uniform(5.0, 9.0, len(block)).astype(np.float32),
            "viewpoints": rng.integers(0, 256, len(block)).astype(np.uint8),
            "last_seen_s": rng.uniform(0.0, 20.0, len(block))})
        placed.append(scoring.PlacedLayer(layer, pose, decays))
    cache = scoring.ScoringCache()

    def check(now):
        layers = scoring._occupied(placed)
        kept = cache.state(layers, now, config)
        _assert_states_equal(kept, scoring.ScoringCache().state(layers, now, config))

    check(21.0)
    tiles = len(cache._map_chunks)
    layer = placed[1].layer
    for cells in (np.array([[3, 4], [4, 4], [3, 5], [-20, 7], [-21, 7]]),  # rewritten
                  np.array([[40, 41], [41, 41]])):  # new cells, outside the layers' extent
        block = layer.block(cells, 21.0)
        v = rng.normal(size=(len(block), 16))
        before = cache.map_chunks_composed
        block.write({"direction": (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(
            np.float32), "s_norm": np.full(len(block), 2.0, np.float32),
            "weight": np.full(len(block), 3.0, np.float32),
            "last_seen_s": np.full(len(block), 21.0)})
        check(21.0)
        landed = np.unique(scoring.pack_cells(np.floor_divide(scoring.place_cells(
            cells, 0.1, placed[1].map_T_layer), scoring.TILE_CELLS)))
        assert 0 < cache.map_chunks_composed - before <= landed.size < tiles / 20
    # A cell's weight written in place, its slot touched: that slot's tile only.
    chunk = next(c for c in placed[2].layer if c.size > 10)
    chunk.weight[7] = 0.0
    chunk.touch(np.array([7]))
    before = cache.map_chunks_composed
    check(21.0)
    assert cache.map_chunks_composed - before == 1
    for now in (22.5, 27.0, 140.0):  # entries fall below the threshold; a new reference time
        check(now)


def test_changed_since_names_the_entries_whose_figures_or_vectors_differ():
    """`_ChunkPart.changed_since`: a vector rewritten (its slot's stamp), a figure changed in
    place and slots added are found; nothing else; another placement compares as all."""
    rng = np.random.default_rng(2)
    config = MappingConfig().replace(fusion={"embedding_dtype": "float32"})
    layer = _random_layer(rng, 40, 4, "float32", 3)
    chunk = max(layer, key=lambda c: c.size)
    p = scoring.PlacedLayer(layer, np.eye(4), False)

    def part(placement=p):
        return scoring._chunk_part(placement, chunk, (chunk.stamp, chunk.size,
                                                      placement.map_T_layer.tobytes(), False,
                                                      None, layer.order_key), 0.0, 0.0, config)

    first = part()
    assert [a.tolist() for a in part().changed_since(first)] == [[], []]
    chunk.set_vectors(np.array([2]), rng.normal(size=(1, 4)))
    chunk.coherence_weight[5] = chunk.coherence_weight[5] + 1.0
    chunk.touch(np.array([5]))
    second = part()
    assert [a.tolist() for a in second.changed_since(first)] == [[2, 5], [2, 5]]
    n = chunk.size
    chunk.allocate(np.array([next(i for i in range(64) if chunk.lookup(np.array([i]))[0] < 0)]),
                   0.0)
    assert [a.tolist() for a in part().changed_since(second)] == [[n], []]
    moved = scoring.PlacedLayer(layer, se2_matrix(0.1, 0.0, 0.0), False)
    assert part(moved).changed_since(second) is None


@pytest.mark.parametrize("dtype", ["float16", "float32"])
@pytest.mark.parametrize("decays", [False, True])
def test_tiles_composed_in_batches_score_as_one_batch(dtype, decays, monkeypatch):
    """`ScoringCache._compose` composes COMPOSE_BATCH_TILES map tiles at a time, and their
    pairs' cosines COSINE_PAIRS at a time (a bounded working set at 10 M cells): a state made
    three tiles and five pairs at a time, and one brought up to date after a change so,
    score bit for bit as the whole map in one batch."""
    rng = np.random.default_rng(5)
    placed = _fleet_of_layers(rng, dtype, decays)
    config = RAW.replace(fusion={"embedding_dtype": dtype, "stm_min_weight": 0.5})
    q = rng.normal(size=(2, 16))

    def scores(cache, now_s=25.0):
        return scoring.score_layers_many(placed, q, now_s, config, cache=cache)

    whole = scores(None)
    monkeypatch.setattr(scoring, "COMPOSE_BATCH_TILES", 3)
    monkeypatch.setattr(scoring, "COSINE_PAIRS", 5)
    cache = scoring.ScoringCache()
    batched = scores(cache)
    assert len(cache._map_chunks) > 4 * 3, "several batches"
    assert cache.cosines.misses > 4 * 5, "several slices of pairs"
    fields = ("cells", "cosine", "coherence", "confidence", "heat", "rank")
    for a, b in zip(whole, batched, strict=True):
        for name in fields:
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    block = placed[1].layer.block(next(iter(placed[1].layer)).cells()[:6], 21.0)
    v = rng.normal(size=(len(block), 16))
    block.write({"direction": (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32),
                 "s_norm": np.full(len(block), 2.0, np.float32),
                 "weight": np.full(len(block), 3.0, np.float32),
                 "last_seen_s": np.full(len(block), 21.0)})
    again = scores(cache, 26.0)
    monkeypatch.setattr(scoring, "COMPOSE_BATCH_TILES", 1 << 20)
    monkeypatch.setattr(scoring, "COSINE_PAIRS", 1 << 20)
    fresh = scores(None, 26.0)
    for a, b in zip(fresh, again, strict=True):
        for name in fields:
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name


@pytest.mark.parametrize("dtype", ["float16", "int8"])
@pytest.mark.parametrize("decays", [False, True])
def test_a_region_pass_scores_the_regions_cells_as_the_full_pass(dtype, decays,
                                                                torch_on_one_thread):
    """An XYZ tile reads only the chunks that meet it: inside its box every figure but the
    rank (whose contrast is the map's) is the full pass's, under rotated, overlapping layers."""
    rng = np.random.default_rng(11)
    placed = _fleet_of_layers(rng, dtype, decays)
    config = MappingConfig().replace(fusion={"embedding_dtype": dtype})
    chunks = sum(len([c for c in p.layer if c.size]) for p in placed)
    for box in [(-0.4, -0.3, 0.35, 0.5), (0.0, 0.0, 2.0, 2.0), (-5.0, -5.0, 5.0, 5.0)]:
        q = rng.normal(size=16)
        full = scoring.restrict(scoring.score_layers(placed, q, 25.0, config), box)
        region = scoring.restrict(scoring.score_layers_many(placed, q[None, :], 25.0, config,
                                                            region_m=box)[0], box)
        assert len(full) > 0
        order_full = np.lexsort(full.cells.T[::-1])
        order_region = np.lexsort(region.cells.T[::-1])
        np.testing.assert_array_equal(full.cells[order_full], region.cells[order_region])
        for name in ("cosine", "coherence", "confidence", "heat"):
            np.testing.assert_array_equal(getattr(region, name)[order_region],
                                          getattr(full, name)[order_full], err_msg=name)
    small = scoring.chunks_meeting(scoring._occupied(placed), (-0.4, -0.3, 0.35, 0.5))
    assert sum(len(c) for _, c in small) < chunks  # the small box read fewer chunks


@pytest.mark.parametrize("decays", [False, True])
def test_a_region_cache_reuses_the_map_caches_pair_cosines(decays, torch_on_one_thread):
    """A cold region (`ScoringCache(cosines_from=...)`) takes its tiles' pair cosines from
    the whole map's cache: it computes none the map has, and scores bit for bit as a region
    pass that computes them all; a vector rewritten since is computed again."""
    rng = np.random.default_rng(12)
    placed = _fleet_of_layers(rng, "float16", decays)
    config = MappingConfig().replace(fusion={"embedding_dtype": "float16"})
    whole = scoring.ScoringCache()
    q = rng.normal(size=(1, 16))
    scoring.score_layers_many(placed, q, 25.0, config, cache=whole)
    box = (-0.4, -0.3, 0.35, 0.5)

    def region(cache):
        return scoring.score_layers_many(placed, q, 25.0, config, cache=cache, region_m=box)[0]

    for rewritten in (False, True):
        if rewritten:  # a cell of the box's overlap seen again: its pairs are new
            p = placed[0]
            block = p.layer.block(np.array([[0, 0], [1, 1], [-1, 2]]), 24.0)
            v = rng.normal(size=(len(block), 16))
            block.write({"direction": (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(
                np.float32), "s_norm": np.full(len(block), 2.0, np.float32),
                "weight": np.full(len(block), 3.0, np.float32),
                "last_seen_s": np.full(len(block), 24.0)})
        fresh, reusing = scoring.ScoringCache(), scoring.ScoringCache(cosines_from=whole)
        a, b = region(fresh), region(reusing)
        for name in ("cells", "cosine", "coherence", "confidence", "heat", "rank"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert fresh.cosines.misses > 0 and fresh.cosines.hits == 0
        assert reusing.cosines.hits == fresh.cosines.misses - reusing.cosines.misses
        assert (reusing.cosines.misses > 0) == rewritten


def test_a_map_keeps_a_region_pass_state_per_box_and_scores_as_a_fresh_pass(
        torch_on_one_thread, monkeypatch):
    """Tiles asked again (another question, a frame later) reuse their box's state: the
    scores stay array_equal to a pass without a cache, and the map keeps REGION_CACHES boxes
    (a box that every chunk meets, the whole map's tile 0/0/0, shares the full pass's)."""
    from crossmaps.services.mapper import fleet as fleet_module
    from crossmaps.services.mapper.fleet import FleetMap
    from tests.helpers import random_frame, small_config

    monkeypatch.setattr(fleet_module, "REGION_CACHES", 2)
    config = small_config().replace(fusion={"embedding_dtype": "float16"})
    fleet = FleetMap(config, 16)
    rng = np.random.default_rng(9)
    whole = (-100.0, -100.0, 100.0, 100.0)  # every chunk meets it: the full pass's cache
    boxes = [(-1.0, -1.0, 0.5, 0.5), whole, (0.0, -2.0, 3.0, 1.0), (-3.0, 0.0, 0.0, 3.0)]
    for i in range(6):
        fleet.integrate("a", float(i), *random_frame(rng, config, 16))
        for box in boxes[: 2 + i % 3]:
            for q in rng.normal(size=(2, 16)):
                got = fleet.scores_many(q[None, :], "stm", region_m=box)[0]
                fresh = scoring.score_layers_many(fleet.placed_layers("stm"), q[None, :],
                                                  fleet.last_update_s, config, region_m=box)[0]
                for name in ("cells", "cosine", "coherence", "confidence", "heat", "rank"):
                    np.testing.assert_array_equal(getattr(got, name), getattr(fresh, name))
        assert len(fleet._region_caches) <= 2
        assert ("stm", whole) not in fleet._region_caches
    assert sum(c.reused for c in fleet._region_caches.values()) > 0


def test_a_maps_target_directions_give_its_cosines():
    """`FleetMap.directions` at a query's targets: unit vectors whose cosine with the query is
    the target cell's (the fused memory's is the STM's or the LTM's, the higher cosine); a
    baseline's likewise, from its one map."""
    from crossmaps.services.mapper.baselines import BASELINES
    from crossmaps.services.mapper.fleet import FleetMap
    from crossmaps.shared.geometry import cell_of
    from tests.helpers import random_frame, small_config

    config = small_config().replace(fusion={"embedding_dtype": "float16"})
    rng = np.random.default_rng(3)
    maps = [FleetMap(config, 16), *(make(config, 16) for make in BASELINES.values())]
    for i in range(8):
        frame = random_frame(rng, config, 16)
        for m in maps:
            m.integrate("a", float(i), *frame)
    for m in maps:
        for memory in ("stm", "ltm", "fused"):
            q = rng.normal(size=16)
            unit = q / np.linalg.norm(q)
            result = m.query(q, memory, top_k=4)
            if memory != "ltm":
                assert result.targets, (type(m).__name__, memory)
            cells = cell_of(np.array([[t.x_m, t.y_m] for t in result.targets]).reshape(-1, 2),
                            config.fusion.resolution_m)
            got = m.directions(cells, memory, q)
            assert np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=2e-3)
            if memory == "fused" and isinstance(m, FleetMap):
                parts = [m.scores(q, part) for part in ("stm", "ltm")]
                want = [max(float(s.cosine[(s.cells == c).all(1)][0])
                             for s in parts if (s.cells == c).all(1).any()) for c in cells]
            else:
                at = [np.flatnonzero((result.scores.cells == c).all(1))[0] for c in cells]
                want = result.scores.cosine[at]
            assert np.allclose(got @ unit, want, atol=2e-3), (type(m).__name__, memory)


def test_a_tile_on_the_chunk_grid_of_a_layer_placed_by_whole_cells_reads_its_own_chunks(
        torch_on_one_thread):
    """A layer shifted by whole cells (no turn) lands each cell's centre on its map cell's:
    a box on its chunk grid reads the chunks inside it (2 x 2 here), not the ring around
    them, and scores its cells as the full pass; a shift of a fraction of a cell keeps the
    ring (its cells may land a cell over)."""
    rng = np.random.default_rng(5)
    config = MappingConfig()
    fusion = config.fusion
    layer = CellLayer(16, fusion.resolution_m, 4, fusion.embedding_dtype)
    side = 4 * fusion.resolution_m
    cells = np.stack(np.meshgrid(np.arange(16), np.arange(16), indexing="ij"),
                     axis=-1).reshape(-1, 2)
    refs = layer.locate(cells, create=True)
    for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
        chunk = layer.chunks[key]
        v = rng.normal(size=(members.size, 16))
        chunk.set_vectors(slots, v / np.linalg.norm(v, axis=1, keepdims=True))
        chunk.s_norm[slots] = rng.uniform(0.1, 5.0, members.size)
        chunk.weight[slots] = rng.uniform(0.5, 10.0, members.size)
        chunk.coherence_weight[slots] = chunk.s_norm[slots] * 2.0
    box = (side, side, 3 * side, 3 * side)  # chunks (1, 1) to (2, 2), shifted by (0, 0)
    for shift_cells, expected in ((3, 4), (3.4, 16)):
        shift = shift_cells * fusion.resolution_m
        placed = [scoring.PlacedLayer(layer, se2_matrix(shift, 0.0, 0.0), decays=False)]
        shifted = (box[0] + 3 * fusion.resolution_m, box[1], box[2] + 3 * fusion.resolution_m,
                   box[3])
        meeting = scoring.chunks_meeting(scoring._occupied(placed), shifted)
        assert sum(len(c) for _, c in meeting) == expected
        q = rng.normal(size=16)
        full = scoring.restrict(scoring.score_layers(placed, q, 0.0, config), shifted)
        region = scoring.restrict(scoring.score_layers_many(
            placed, q[None, :], 0.0, config, region_m=shifted)[0], shifted)
        assert len(full) == 64 if shift_cells == 3 else len(full) > 0
        order_full = np.lexsort(full.cells.T[::-1])
        order_region = np.lexsort(region.cells.T[::-1])
        np.testing.assert_array_equal(full.cells[order_full], region.cells[order_region])
        np.testing.assert_array_equal(full.heat[order_full], region.heat[order_region])
