"""Fusion and promotion: hand-computed updates, properties, and the reference implementation."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crossmaps.services.mapper import cells as cells_module
from crossmaps.services.mapper import rules
from crossmaps.services.mapper.cells import CellLayer
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.services.mapper.fusion import (
    ProjectedFrame,
    fuse_frame,
    project_frame,
    promote,
    recent_contradictions,
)
from crossmaps.services.mapper.reference import ReferenceMap
from crossmaps.shared.config import FusionConfig, MappingConfig
from tests.helpers import random_frame, small_config


def _frame(stamp, cells, pairs, conf, pair_embeddings, camera_xy):
    return ProjectedFrame(stamp_s=stamp, cells=np.asarray(cells, np.int64),
                          pair=np.asarray(pairs, np.int64), confidence=np.asarray(conf, float),
                          pair_embeddings=np.asarray(pair_embeddings, np.float32),
                          camera_xy_m=np.asarray(camera_xy, float))


def _cell(layer, ix, iy):
    data = layer.gather()
    row = np.flatnonzero((data["cells"][:, 0] == ix) & (data["cells"][:, 1] == iy))[0]
    return {k: v[row] for k, v in data.items()}


def test_fusion_hand_computed_two_frames():
    fusion = FusionConfig(resolution_m=0.1, embedding_dtype="float32", stm_half_life_s=120.0)
    layer = CellLayer(2, 0.1, 8, "float32")
    # t = 0: two points in cell (0, 0) with e = (1, 0), c = 0.5 and 0.3; camera bearing 0 deg.
    fuse_frame(layer, _frame(0.0, [[0, 0], [0, 0]], [0, 0], [0.5, 0.3], [[1, 0]], [1.0, 0.05]),
               fusion)
    cell = _cell(layer, 0, 0)
    np.testing.assert_allclose(cell["direction"] * cell["s_norm"], [0.8, 0.0], atol=1e-6)
    assert cell["weight"] == pytest.approx(0.8)
    assert cell["count"] == 2 and cell["viewpoints"] == 0b1

    # t = 120 s (one half-life): lambda = 0.5, so W = 0.4 and S = (0.4, 0) before the update.
    # The new e = (0, 1) has cos 0 with the cell: gate 0.05 + 0.95 / 1.15^2 = 0.768337,
    # so c' = 0.4 * 0.768337 = 0.307335; S = (0.4, 0.307335), W = 0.707335.
    fuse_frame(layer, _frame(120.0, [[0, 0]], [0], [0.4], [[0, 1]], [0.05, 1.0]), fusion)
    cell = _cell(layer, 0, 0)
    gate = 0.05 + 0.95 / 1.15 ** 2
    s = np.array([0.4, 0.4 * gate])
    np.testing.assert_allclose(cell["direction"] * cell["s_norm"], s, rtol=1e-5)
    np.testing.assert_allclose(cell["direction"], s / np.linalg.norm(s), rtol=1e-5)  # e_C
    assert cell["weight"] == pytest.approx(0.4 + 0.4 * gate, rel=1e-6)
    assert cell["weight"] == pytest.approx(0.707335, rel=1e-5)
    coh = rules.coherence(cell["s_norm"], cell["coherence_weight"])
    assert coh == pytest.approx(np.linalg.norm(s) / (0.4 + 0.4 * gate), rel=1e-5)
    assert coh == pytest.approx(0.713155, rel=1e-4)
    assert cell["viewpoints"] == 0b101  # bins 0 and 2 (bearing 90 deg)
    assert cell["last_seen_s"] == 120.0 and cell["first_seen_s"] == 0.0


def test_s_does_not_decay_when_disabled():
    fusion = FusionConfig(decay_embedding=False, embedding_dtype="float32", stm_half_life_s=120.0)
    layer = CellLayer(2, fusion.resolution_m, 8, "float32")
    fuse_frame(layer, _frame(0.0, [[0, 0]], [0], [1.0], [[1, 0]], [1, 0]), fusion)
    fuse_frame(layer, _frame(120.0, [[0, 0]], [0], [1.0], [[1, 0]], [1, 0]), fusion)
    cell = _cell(layer, 0, 0)
    assert cell["s_norm"] == pytest.approx(2.0)       # S kept whole
    assert cell["weight"] == pytest.approx(1.5)       # W = 0.5 * 1 + 1
    assert rules.coherence(cell["s_norm"], cell["coherence_weight"]) == pytest.approx(1.0)


def test_weight_cap_keeps_direction_and_coherence():
    fusion = FusionConfig(stm_weight_cap=1.0, embedding_dtype="float32")
    layer = CellLayer(2, fusion.resolution_m, 8, "float32")
    fuse_frame(layer, _frame(0.0, [[0, 0], [0, 0]], [0, 1], [2.0, 2.0],
                             [[1, 0], [0.6, 0.8]], [1, 0]), fusion)
    cell = _cell(layer, 0, 0)
    assert cell["weight"] == pytest.approx(1.0)
    s = np.array([3.2, 1.6]) / 4.0  # (2 e1 + 2 e2) scaled by cap / W = 1 / 4
    np.testing.assert_allclose(cell["direction"] * cell["s_norm"], s, rtol=1e-6)
    assert rules.coherence(cell["s_norm"], cell["coherence_weight"]) == pytest.approx(
        np.linalg.norm([3.2, 1.6]) / 4.0, rel=1e-6)


def test_point_embedding_mixes_coarse_and_fine():
    config = small_config()
    depth, intrinsics, pose, embeddings, layout = random_frame(np.random.default_rng(3),
                                                               config, dim=8)
    frame = project_frame(depth, intrinsics, pose, embeddings, layout, config, 0.0)
    # Take the first point and rebuild its embedding by hand.
    u, v = 4, 4
    coarse = (v * 2 // 48) * 4 + (u * 4 // 64)
    fine = 8 + (v * 4 // 48) * 8 + (u * 8 // 64)
    e_c = embeddings[coarse] / np.linalg.norm(embeddings[coarse])
    e_f = embeddings[fine] / np.linalg.norm(embeddings[fine])
    mixed = 0.35 * e_c + 0.65 * e_f
    expected = mixed / np.linalg.norm(mixed)
    first_valid = np.isfinite(depth[4, 4]) and 0.2 <= depth[4, 4] <= 8.0
    assert first_valid
    np.testing.assert_allclose(frame.pair_embeddings[frame.pair[0]], expected, rtol=1e-5)
    boost = 0.35 * 0.6 + 0.65 * 1.0
    assert frame.confidence[0] == pytest.approx(max(0.02, math.exp(-depth[4, 4] / 2.5)) * boost)


def _compare(fleet_layer, reference_cells, rtol):
    data = fleet_layer.gather()
    assert len(data["cells"]) == len(reference_cells)
    for row, (ix, iy) in enumerate(data["cells"].tolist()):
        ref = reference_cells[(ix, iy)]
        s = data["direction"][row].astype(np.float64) * data["s_norm"][row]
        np.testing.assert_allclose(s, ref.s, rtol=rtol, atol=rtol * max(1.0, np.abs(ref.s).max()))
        assert data["weight"][row] == pytest.approx(ref.weight, rel=rtol, abs=1e-9)
        assert data["coherence_weight"][row] == pytest.approx(ref.coherence_weight, rel=rtol)
        assert data["count"][row] == ref.count
        assert data["viewpoints"][row] == ref.viewpoints
        assert data["passes"][row] == ref.passes
        assert data["top_m"][row] == pytest.approx(ref.top_m, abs=2e-3)
        assert data["first_seen_s"][row] == ref.first_seen_s
        assert data["last_seen_s"][row] == ref.last_seen_s
        assert data["mean_seen_s"][row] == pytest.approx(ref.mean_seen_s, rel=rtol, abs=1e-6)


@pytest.mark.parametrize("max_table_cells", [cells_module.MAX_TABLE_CELLS, 0],
                         ids=["presence-table", "sorted"])
@pytest.mark.parametrize("decay_embedding", [True, False])
@pytest.mark.parametrize("dtype,rtol", [("float32", 2e-5), ("float16", 2e-2)])
def test_vectorised_fusion_matches_reference(decay_embedding, dtype, rtol, max_table_cells,
                                              monkeypatch):
    # min_passes_by_bins 1: bins alone promote, so that this short random run promotes often
    _fuse_against_reference(decay_embedding, dtype, rtol, max_table_cells, monkeypatch,
                            {"min_passes_by_bins": 1})


@pytest.mark.parametrize("dtype,rtol", [("float32", 2e-5), ("float16", 2e-2)])
def test_retirement_and_evidence_age_match_reference(dtype, rtol):
    # The rules chosen on train: one place seen from two poses as theme A on two passes
    # (4 s apart > pass_gap_s: promoted by bins and passes), then, 22 s later, as theme B:
    # B's disagreeing pass restarts the count at 1, so B is not promoted, but it is confident
    # enough to retire the landmarks of A that it contradicts.
    config = small_config().replace(
        fusion={"stm_weight_cap": 3.0, "stm_half_life_s": 5.0, "pass_gap_s": 2.9,
                "embedding_dtype": dtype},
        promotion={"min_confidence": 0.2, "min_coherence": 0.1, "contradiction_cos": 0.6,
                   "retire_min_confidence": 0.1})
    rng = np.random.default_rng(3)
    dim = 12
    geometry = [random_frame(rng, config, dim)[:3] for _ in range(2)]
    layout = random_frame(rng, config, dim)[4]
    themes = rng.normal(size=(2, dim))
    fleet, reference = FleetMap(config, dim), ReferenceMap(config, dim)
    stamps = ([(0.0, 0), (1.5, 0), (3.0, 0), (7.0, 0), (8.5, 0), (10.0, 0)]
              + [(32.0 + 0.5 * i, 1) for i in range(3)])
    for i, (stamp, theme) in enumerate(stamps):
        depth, intrinsics, pose = geometry[i % 2]
        embeddings = (0.3 * rng.normal(size=(layout.tile_count, dim)) + themes[theme])
        embeddings = embeddings.astype(np.float32)
        fleet.integrate("r", stamp, depth, intrinsics, pose, embeddings, layout)
        reference.integrate(depth, intrinsics, pose, embeddings, layout, stamp)
    rover = fleet.rovers["r"]
    assert len(rover.ltm) > 0, "the test must promote"
    assert fleet.retired_landmarks > 0, "the test must retire landmarks by recent evidence"
    assert any(c.weight == 0 for c in reference.ltm.values())
    _compare(rover.stm, reference.stm, rtol)
    _compare(rover.ltm, reference.ltm, rtol * 5)


@pytest.mark.parametrize("dtype,rtol", [("float32", 2e-5), ("float16", 2e-2)])
@pytest.mark.parametrize("seed,heights", [(11, None), (12, (0.6, 0.9, 1.2))],
                         ids=["default-heights", "samples-from-0.6m"])
def test_retirement_by_misses_matches_reference(dtype, rtol, seed, heights, monkeypatch):
    # Random depth puts each landmark's column now behind, now in front of the surface seen:
    # misses count, presences reset them, and two misses in a row retire a landmark (and
    # empty its STM cell), in the fleet as in the reference. With samples from 0.6 m up, some
    # landmarks stand lower than every sample: those beside a retired one that agree with it
    # go with it. A landmark that the frame promoting it sees through is withdrawn at once.
    promotion = {"min_confidence": 0.2, "min_coherence": 0.1, "min_passes_by_bins": 1,
                 "retire_after_misses": 2, "miss_margin_m": 0.1}
    if heights is not None:
        promotion["miss_heights_m"] = heights
    config = small_config().replace(
        fusion={"stm_weight_cap": 3.0, "stm_half_life_s": 5.0, "pass_gap_s": 2.9,
                "embedding_dtype": dtype}, promotion=promotion)
    spilled = []
    retire_spill = FleetMap._retire_spill

    def counted(self, centres_m, vectors):
        out = retire_spill(self, centres_m, vectors)
        spilled.append(out.shape[0])
        return out

    withdrawn = []
    judge_columns = FleetMap._judge_columns

    def judged(self, *args, **kwargs):
        out = judge_columns(self, *args, **kwargs)
        withdrawn.append(out[2])
        return out

    monkeypatch.setattr(FleetMap, "_retire_spill", counted)
    monkeypatch.setattr(FleetMap, "_judge_columns", judged)
    rng = np.random.default_rng(seed)
    dim = 12
    fleet, reference = FleetMap(config, dim), ReferenceMap(config, dim)
    theme = rng.normal(size=dim)
    for i in range(10):
        depth, intrinsics, pose, embeddings, layout = random_frame(rng, config, dim)
        embeddings = (0.4 * embeddings + theme).astype(np.float32)
        fleet.integrate("r", 1.5 * i, depth, intrinsics, pose, embeddings, layout)
        reference.integrate(depth, intrinsics, pose, embeddings, layout, 1.5 * i)
    rover = fleet.rovers["r"]
    assert fleet.retired_landmarks > 0, "the test must retire landmarks by misses"
    assert sum(withdrawn) > 0, "the test must withdraw landmarks as they are promoted"
    if heights is None:
        assert any(c.passes == 1 for c in reference.ltm.values()), "the test must count misses"
        lows = config.promotion.miss_heights_m
        tops = [c.top_m for c in reference.ltm.values() if np.any(c.s)]
        assert any(min(lows) <= t < max(lows) for t in tops), \
            "the test must judge landmarks by part of their column"
    else:
        assert sum(spilled) > 0, "the test must retire low landmarks beside retired ones"
    _compare(rover.stm, reference.stm, rtol)
    _compare(rover.ltm, reference.ltm, rtol * 5)


def _fuse_against_reference(decay_embedding, dtype, rtol, max_table_cells, monkeypatch,
                            promotion):
    monkeypatch.setattr(cells_module, "MAX_TABLE_CELLS", max_table_cells)
    config = small_config().replace(
        fusion={"decay_embedding": decay_embedding, "embedding_dtype": dtype,
                "stm_weight_cap": 3.0, "stm_half_life_s": 5.0, "pass_gap_s": 2.9},
        promotion={"min_confidence": 0.2, "min_coherence": 0.1, "ltm_weight_cap": 4.0,
                   "contradiction_cos": 0.6, "min_confidence_by_passes": 0.15, **promotion})
    rng = np.random.default_rng(7)
    dim = 12
    fleet, reference = FleetMap(config, dim), ReferenceMap(config, dim)
    themes = rng.normal(size=(2, dim))
    for i in range(10):
        depth, intrinsics, pose, embeddings, layout = random_frame(rng, config, dim)
        # frames alternate between two scene "themes" so gates, caps and LTM replacement fire
        embeddings = 0.4 * embeddings + themes[(i // 3) % 2]
        stamp = 1.5 * i
        fleet.integrate("r", stamp, depth, intrinsics, pose, embeddings, layout)
        reference.integrate(depth, intrinsics, pose, embeddings, layout, stamp)
    rover = fleet.rovers["r"]
    assert len(rover.ltm) > 0, "the test must exercise promotion"
    assert max(cell.passes for cell in reference.stm.values()) >= 2, "the test must count passes"
    assert any(bin(reference.stm[key].viewpoints).count("1") < 2 for key in reference.ltm), \
        "the test must promote by passes"
    _compare(rover.stm, reference.stm, rtol)
    _compare(rover.ltm, reference.ltm, rtol * 5)


@pytest.mark.parametrize("max_table_cells", [cells_module.MAX_TABLE_CELLS, 0])
def test_block_of_points_by_table_and_by_sorting(max_table_cells, monkeypatch):
    monkeypatch.setattr(cells_module, "MAX_TABLE_CELLS", max_table_cells)
    rng = np.random.default_rng(3)
    points = rng.integers(-40, 40, size=(500, 2)) + np.array([-2**31 + 50, 2**31 - 50])
    layer = CellLayer(4, 0.1, 8, "float32")
    block, index = layer.block_of_points(points, stamp_s=2.0)
    cells = block.cells
    assert len({tuple(c) for c in cells.tolist()}) == len(cells)
    assert {tuple(c) for c in cells.tolist()} == {tuple(c) for c in points.tolist()}
    np.testing.assert_array_equal(cells[index], points)
    # every run's cells live in its chunk, at the slots the chunk gives them
    for chunk, start, end, slots in block._runs:
        np.testing.assert_array_equal(chunk.cells()[slots], cells[start:end])
    assert len(layer) == len(cells)


frames_strategy = st.lists(
    st.tuples(st.floats(0.0, 1000.0), st.integers(0, 2**31 - 1)), min_size=1, max_size=6)


@settings(max_examples=25, deadline=None)
@given(frames_strategy, st.booleans(), st.floats(0.5, 100.0))
def test_coherence_stays_in_unit_interval(frames, decay_embedding, cap):
    config = small_config().replace(fusion={"decay_embedding": decay_embedding,
                                            "stm_weight_cap": cap, "stm_half_life_s": 3.0},
                                    promotion={"min_confidence": 0.0, "min_coherence": 0.0})
    fleet = FleetMap(config, 6)
    for stamp, seed in frames:
        depth, intrinsics, pose, embeddings, layout = random_frame(
            np.random.default_rng(seed), config, 6)
        fleet.integrate("r", stamp, depth, intrinsics, pose, embeddings, layout)
    for layer in (fleet.rovers["r"].stm, fleet.rovers["r"].ltm):
        data = layer.gather()
        with np.errstate(divide="ignore", invalid="ignore"):
            raw = data["s_norm"].astype(float) / data["coherence_weight"]
        raw = raw[data["coherence_weight"] > 0]
        assert np.all(raw <= 1.0 + 1e-5) and np.all(raw >= 0.0)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(1e-3, 1e3))
def test_invariant_to_the_scale_of_input_embeddings(seed, factor):
    config = small_config()
    maps = []
    for scale in (1.0, factor):
        fleet = FleetMap(config, 8)
        rng = np.random.default_rng(seed)
        for i in range(3):
            depth, intrinsics, pose, embeddings, layout = random_frame(rng, config, 8)
            fleet.integrate("r", float(i), depth, intrinsics, pose, embeddings * scale, layout)
        maps.append(fleet.rovers["r"].stm.gather())
    np.testing.assert_allclose(maps[0]["direction"], maps[1]["direction"], atol=1e-5)
    np.testing.assert_allclose(maps[0]["weight"], maps[1]["weight"], rtol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.floats(0.0, 1e4), st.floats(0.0, 1e4), st.floats(1.0, 1e3))
def test_decay_is_monotone_in_elapsed_time(a, b, half_life):
    lo, hi = sorted((a, b))
    assert rules.decay_factor(hi, half_life) <= rules.decay_factor(lo, half_life)


def test_query_confidence_falls_with_time_since_seen():
    config = small_config()
    fleet = FleetMap(config, 8)
    depth, intrinsics, pose, embeddings, layout = random_frame(np.random.default_rng(1), config, 8)
    fleet.integrate("r", 0.0, depth, intrinsics, pose, embeddings, layout)
    q = embeddings[0]
    early = fleet.scores(q, "stm", now_s=1.0).confidence
    late = fleet.scores(q, "stm", now_s=60.0).confidence
    assert np.all(late <= early) and np.any(late < early)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 12))
def test_one_viewpoint_never_promotes(seed, frames):
    # Even with every other threshold at zero, a camera that never moves sees each cell from one
    # bearing bin, so nothing reaches the LTM.
    config = small_config().replace(promotion={"min_confidence": 0.0, "min_coherence": 0.0})
    rng = np.random.default_rng(seed)
    depth, intrinsics, pose, embeddings, layout = random_frame(rng, config, 8)
    fleet = FleetMap(config, 8)
    for i in range(frames):
        noisy = embeddings + 0.1 * rng.normal(size=embeddings.shape)
        fleet.integrate("r", float(i), depth, intrinsics, pose, noisy, layout)
    assert len(fleet.rovers["r"].stm) > 0
    assert len(fleet.rovers["r"].ltm) == 0


def _promotion_setup(stm_direction, ltm_direction):
    config = MappingConfig().replace(fusion={"embedding_dtype": "float32",
                                             "confidence_saturation_w": 5.0},
                                     promotion={"min_confidence": 0.45, "gain": 1.0,
                                                "min_passes_by_bins": 1})
    stm = CellLayer(2, 0.1, 8, "float32")
    ltm = CellLayer(2, 0.1, 8, "float32")
    fusion = config.fusion
    # Four strong observations from two bearings: W = 8, coherence 1, bins 2.
    fuse_frame(stm, _frame(0.0, [[0, 0]] * 2, [0, 0], [2.0, 2.0], [stm_direction], [1, 0.05]),
               fusion)
    result = fuse_frame(stm, _frame(0.0, [[0, 0]] * 2, [0, 0], [2.0, 2.0], [stm_direction],
                                    [0.05, 1.0]), fusion)
    if ltm_direction is not None:
        refs = ltm.locate(np.array([[0, 0]]), create=True)
        chunk = ltm.chunks[refs.chunk_keys[0]]
        slot = refs.slots[0][0]
        chunk.direction[slot] = ltm_direction
        chunk.s_norm[slot] = chunk.weight[slot] = chunk.coherence_weight[slot] = 1.0
        chunk.count[slot] = 1
    return config, result, ltm


def test_promotion_evidence_hand_computed():
    config, result, ltm = _promotion_setup([1.0, 0.0], None)
    promoted = promote(result, ltm, 0.0, config)
    assert promoted.qualifies.tolist() == [True]
    np.testing.assert_allclose(promoted.direction, [[1.0, 0.0]], atol=1e-6)
    # conf = min(1, (1 - e^(-8/5)) * (1 + 0.7 * 2/8)) = 0.798103 * 1.175 = 0.937771
    # shaped coherence of 1 is 1; evidence = 0.937771 * 1 * gain 1
    cell = _cell(ltm, 0, 0)
    assert cell["weight"] == pytest.approx((1 - math.exp(-1.6)) * 1.175, rel=1e-6)
    np.testing.assert_allclose(cell["direction"], [1.0, 0.0], atol=1e-6)
    # The default gain (6, chosen on train) scales the evidence, W and S together: LTM
    # confidence min(1, (1 - e^(-6 * 0.937772 / 2)) * 1.175) = 1, not (1 - e^-0.47) * 1.175.
    config, result, ltm = _promotion_setup([1.0, 0.0], None)
    promote(result, ltm, 0.0, config.replace(promotion={"gain": 6.0}))
    cell = _cell(ltm, 0, 0)
    assert cell["weight"] == pytest.approx(6 * (1 - math.exp(-1.6)) * 1.175, rel=1e-6)
    assert cell["coherence_weight"] == pytest.approx(cell["weight"], rel=1e-6)


def test_ltm_landmark_replaced_on_contradiction():
    config, result, ltm = _promotion_setup([1.0, 0.0], [0.0, 1.0])  # cos 0 < 0.7
    promote(result, ltm, 0.0, config)
    cell = _cell(ltm, 0, 0)
    np.testing.assert_allclose(cell["direction"], [1.0, 0.0], atol=1e-6)
    assert cell["weight"] == pytest.approx((1 - math.exp(-1.6)) * 1.175 * 2.5, rel=1e-6)


def test_floor_where_an_object_stood_replaces_its_landmark():
    # The texts of floor and of a plant lie at cos 0.36: above the authors' 0.25, so a removal
    # never contradicted the plant's landmark; below 0.7, so now the floor replaces it with
    # evidence (1 - e^(-1.6)) * 1.175 * replacement gain 2.5.
    plant = [0.36, math.sqrt(1 - 0.36 ** 2)]
    config, result, ltm = _promotion_setup([1.0, 0.0], plant)
    promote(result, ltm, 0.0, config)
    cell = _cell(ltm, 0, 0)
    np.testing.assert_allclose(cell["direction"], [1.0, 0.0], atol=1e-6)
    assert cell["weight"] == pytest.approx((1 - math.exp(-1.6)) * 1.175 * 2.5, rel=1e-6)
    old_rule = config.replace(promotion={"contradiction_cos": 0.25})
    config, result, ltm = _promotion_setup([1.0, 0.0], plant)
    promote(result, ltm, 0.0, old_rule)
    assert _cell(ltm, 0, 0)["weight"] == pytest.approx(1.0 + (1 - math.exp(-1.6)) * 1.175,
                                                       rel=1e-6)


def test_ltm_landmark_accumulates_when_consistent():
    config, result, ltm = _promotion_setup([1.0, 0.0], [0.8, 0.6])  # cos 0.8 >= 0.7
    promote(result, ltm, 0.0, config)
    cell = _cell(ltm, 0, 0)
    evidence = (1 - math.exp(-1.6)) * 1.175
    s = np.array([0.8, 0.6]) + evidence * np.array([1.0, 0.0])
    np.testing.assert_allclose(cell["direction"] * cell["s_norm"], s, rtol=1e-5)
    assert cell["weight"] == pytest.approx(1.0 + evidence, rel=1e-6)


def test_passes_counted_by_hand():
    # pass_gap_s 10, pass_agreement_cos 0.7. Cell (0, 0) with e = (1, 0) at t = 0: 1 pass.
    # t = 5 (gap 5 < 10): the same pass. t = 20 (gap 15), e = (0.8, 0.6): cos 0.8 >= 0.7, pass 2.
    # t = 40 (gap 20), e = (0, 1): cos with the cell's direction < 0.7, the count restarts at 1.
    fusion = FusionConfig(resolution_m=0.1, embedding_dtype="float32")
    layer = CellLayer(2, 0.1, 8, "float32")
    expected = [(0.0, [1, 0], 1), (5.0, [1, 0], 1), (20.0, [0.8, 0.6], 2), (40.0, [0, 1], 1)]
    for stamp, e, passes in expected:
        result = fuse_frame(layer, _frame(stamp, [[0, 0]], [0], [1.0], [e], [1.0, 0.05]), fusion)
        assert _cell(layer, 0, 0)["passes"] == passes, stamp
        assert result.state["passes"].tolist() == [passes]
    # At t = 40 the cell's direction is that of (1 + 1 + 0.8, 0.6) (decay keeps directions):
    # cos with (0, 1) = 0.6 / |(2.8, 0.6)| = 0.2095 < 0.7.


def test_one_side_promotes_by_passes_and_never_in_one_pass():
    # A cell seen from one bin only: W = 8, confidence min(1, (1 - e^-4) * (1 + 0.7/8)) = 1,
    # but bins 1 < k = 2, so one pass never promotes ...
    config = MappingConfig().replace(fusion={"embedding_dtype": "float32"})
    stm = CellLayer(2, 0.1, 8, "float32")
    ltm = CellLayer(2, 0.1, 8, "float32")
    frame = _frame(0.0, [[0, 0]] * 8, [0] * 8, [1.0] * 8, [[1.0, 0.0]], [1.0, 0.05])
    result = fuse_frame(stm, frame, config.fusion)
    assert not promote(result, ltm, 0.0, config).qualifies.any()
    # ... a second pass 12 s later (gap >= 10 s, the same class) does: passes 2, bins 1,
    # 1 + 2 - 1 >= 2, confidence >= min_confidence_by_passes (0.4).
    again = _frame(12.0, [[0, 0]] * 8, [0] * 8, [1.0] * 8, [[1.0, 0.0]], [1.0, 0.05])
    result = fuse_frame(stm, again, config.fusion)
    assert result.state["passes"].tolist() == [2]
    assert promote(result, ltm, 12.0, config).qualifies.tolist() == [True]
    # Without the passes rule (min_passes out of reach) it would not have.
    strict = config.replace(promotion={"min_passes": 255})
    assert not promote(result, CellLayer(2, 0.1, 8, "float32"), 12.0, strict).qualifies.any()


def test_bins_need_two_passes_by_hand():
    # Two bins in one burst (the same pass) no longer promote; two bins over two separate
    # agreeing passes do (min_passes_by_bins 2).
    prom = MappingConfig().promotion
    bins = np.array([2, 2, 3, 1])
    passes = np.array([1, 2, 1, 2])
    assert rules.qualifies_by_bins(bins, passes, prom).tolist() == [False, True, False, False]
    config = MappingConfig().replace(fusion={"embedding_dtype": "float32"})
    stm, ltm = CellLayer(2, 0.1, 8, "float32"), CellLayer(2, 0.1, 8, "float32")
    burst = [_frame(0.0, [[0, 0]] * 4, [0] * 4, [1.0] * 4, [[1.0, 0.0]], xy)
             for xy in ([1.0, 0.05], [0.05, 1.0])]
    for frame in burst:
        result = fuse_frame(stm, frame, config.fusion)
    # W = 8, bins 2: confidence 1 >= 0.6, coherence 1, but one pass
    assert not promote(result, ltm, 0.0, config).qualifies.any()
    again = _frame(12.0, [[0, 0]] * 4, [0] * 4, [1.0] * 4, [[1.0, 0.0]], [1.0, 0.05])
    result = fuse_frame(stm, again, config.fusion)
    assert result.state["passes"].tolist() == [2]
    assert promote(result, ltm, 12.0, config).qualifies.tolist() == [True]


def test_recent_evidence_retires_without_promoting():
    # A landmark (0.36, 0.93) (a plant) where the STM now holds (1, 0) (floor) from one pass:
    # not promoted (one pass), but its confidence reaches retire_min_confidence: retired.
    plant = [0.36, math.sqrt(1 - 0.36 ** 2)]
    config, result, ltm = _promotion_setup([1.0, 0.0], plant)
    config = config.replace(promotion={"min_passes_by_bins": 2, "retire_min_confidence": 0.5})
    promoted = promote(result, ltm, 0.0, config)
    assert not promoted.qualifies.any()
    recent = recent_contradictions(result, promoted, 0.0, config)
    # confidence (1 - e^(-8/5)) * 1.175 = 0.9378 >= 0.5, shaped coherence 1 >= 0.35
    assert recent.qualifies.tolist() == [True]
    np.testing.assert_allclose(recent.direction, [[1.0, 0.0]], atol=1e-6)
    assert not recent_contradictions(result, promoted, 0.0, config.replace(
        promotion={"retire_min_confidence": 0.95})).qualifies.any()
    assert not recent_contradictions(result, promoted, 0.0, config.replace(
        promotion={"retire_min_confidence": None})).qualifies.any()


def test_passes_rule_by_hand():
    prom = MappingConfig().promotion  # k = 2, min_passes = 2
    bins = np.array([1, 1, 0, 2, 1])
    passes = np.array([1, 2, 2, 1, 3])
    assert rules.qualifies_by_passes(bins, passes, prom).tolist() == [False, True, False,
                                                                      False, True]
    k3 = MappingConfig().replace(promotion={"min_viewpoint_bins": 3}).promotion
    # bins + passes - 1 >= 3: (1, 2) -> 2 no; (2, 2) -> 3 yes; (1, 3) -> 3 yes
    assert rules.qualifies_by_passes(np.array([1, 2, 1]), np.array([2, 2, 3]),
                                     k3).tolist() == [False, True, True]
