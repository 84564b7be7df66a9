"""The evaluation harness: each metric on hand-built cases, the baselines' rules by hand, and one
short scenario end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest

from crossmaps.services.mapper.baselines import LatestMap, MeanMap, frame_cell_sums
from crossmaps.services.mapper.fusion import ProjectedFrame
from crossmaps.services.mapper.scoring import CellScores, Target
from crossmaps.shared.config import MappingConfig, TileScale, TilingConfig
from crossmaps.shared.geometry import Intrinsics
from crossmaps.shared.sim.scenario import ROOM_CLASSES, PlacedObject
from crossmaps.shared.tiles import TileLayout
from crossmaps.tools.evaluation import (
    FUSIONS,
    TABLE_MARKERS,
    BestClasses,
    EvaluationError,
    average_precision,
    best_classes,
    cell_truth,
    expected_calibration_error,
    footprint_distance_m,
    markdown_table,
    object_cells,
    precision_recall,
    run_eval,
    target_distance_m,
    update_readme_table,
)

NAMES = (*ROOM_CLASSES, "chair", "table")
FLOOR, WALL, CEILING, CHAIR, TABLE = range(5)


def placed(class_name: str, centre: tuple[float, float], size: tuple[float, float],
           shape: str = "box", yaw_deg: float = 0.0, present: bool = True) -> PlacedObject:
    return PlacedObject(index=0, class_name=class_name, centre_m=centre,
                        size_m=(size[0], size[1], 0.8), shape=shape,
                        yaw_rad=math.radians(yaw_deg), base_z_m=0.0, present=present)


# ---------------------------------------------------------------------------------------------
# Average precision and calibration.


def test_average_precision_of_a_known_ranking() -> None:
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    labels = np.array([True, False, True, False])
    # Positives at ranks 1 and 3: (1/1 + 2/3) / 2.
    assert average_precision(scores, labels) == pytest.approx((1.0 + 2.0 / 3.0) / 2.0)
    assert average_precision(scores, ~labels) == pytest.approx((1.0 / 2.0 + 2.0 / 4.0) / 2.0)
    assert average_precision(scores, np.ones(4, bool)) == pytest.approx(1.0)


def test_average_precision_treats_ties_as_one_threshold_and_needs_positives() -> None:
    assert average_precision(np.array([1.0, 1.0]), np.array([False, True])) == pytest.approx(0.5)
    assert average_precision(np.array([1.0, 1.0]), np.array([True, False])) == pytest.approx(0.5)
    assert average_precision(np.array([0.3, 0.2]), np.array([False, False])) == 0.0
    with pytest.raises(ValueError):
        average_precision(np.zeros(3), np.zeros(2, bool))


def test_expected_calibration_error_of_known_bins() -> None:
    confidence = np.array([0.05, 0.05, 0.95, 0.95])
    correct = np.array([False, False, True, False])
    # Bin 0: accuracy 0 vs 0.05; bin 9: accuracy 0.5 vs 0.95; each holds half the samples.
    assert expected_calibration_error(confidence, correct) == pytest.approx(
        0.5 * 0.05 + 0.5 * 0.45)
    # A confidence of exactly 1 falls in the last bin; perfect calibration scores 0.
    assert expected_calibration_error(np.ones(3), np.ones(3, bool)) == pytest.approx(0.0)
    assert expected_calibration_error(np.ones(4), np.array([1, 0, 0, 0], bool)) == \
        pytest.approx(0.75)
    assert expected_calibration_error(np.zeros(0), np.zeros(0, bool)) is None


# ---------------------------------------------------------------------------------------------
# The top-1 distance rule.


def test_footprint_distance_of_boxes_and_cylinders() -> None:
    box = placed("table", (0.0, 0.0), (1.0, 0.5))
    assert footprint_distance_m(box, 0.2, 0.1) == 0.0
    assert footprint_distance_m(box, 1.0, 0.0) == pytest.approx(0.5)
    assert footprint_distance_m(box, 0.5 + 0.3, 0.25 + 0.4) == pytest.approx(0.5)
    turned = placed("table", (0.0, 0.0), (1.0, 0.5), yaw_deg=90.0)
    assert footprint_distance_m(turned, 0.0, 1.0) == pytest.approx(0.5)
    assert footprint_distance_m(turned, 1.0, 0.0) == pytest.approx(0.75)
    cylinder = placed("chair", (1.0, 1.0), (0.5, 0.5), shape="cylinder")
    assert footprint_distance_m(cylinder, 2.0, 1.0) == pytest.approx(0.75)


def test_target_distance_uses_present_instances_of_the_right_class() -> None:
    objects = [placed("chair", (0.0, 0.0), (0.4, 0.4)),
               placed("chair", (3.0, 0.0), (0.4, 0.4), present=False),
               placed("table", (3.0, 3.0), (0.4, 0.4))]
    target = Target(x_m=3.0, y_m=0.0, score=1.0, confidence=1.0, memory="ltm",
                    probability=1.0)
    # The chair at (3, 0) is gone: the nearest present chair is 2.8 m from its footprint.
    assert target_distance_m(target, objects, "chair") == pytest.approx(2.8)
    near = Target(x_m=0.6, y_m=0.0, score=1.0, confidence=1.0, memory="ltm",
                  probability=1.0)
    assert target_distance_m(near, objects, "chair") == pytest.approx(0.4)  # within 0.5 m
    assert target_distance_m(None, objects, "chair") is None
    assert target_distance_m(near, objects, "sofa") is None


# ---------------------------------------------------------------------------------------------
# Precision and recall of a fabricated layer.


CHAIR_OBJ = placed("chair", (1.0, 1.0), (0.45, 0.45))  # spans 0.775 .. 1.225 in x and y
ROOM = (2.0, 2.0)


def test_cell_truth_of_inner_edge_floor_and_wall_cells() -> None:
    cells = np.array([[9, 9], [5, 5], [7, 10], [0, 5], [8, 10], [13, 10]])
    truth = cell_truth(cells, 0.1, [CHAIR_OBJ], NAMES, ROOM)
    allowed = truth.allowed
    assert allowed[0].tolist() == [False, False, False, True, False]   # inside: chair only
    assert allowed[1].tolist() == [True, False, False, False, False]   # open floor
    assert allowed[2].tolist() == [True, False, False, True, False]    # straddles the edge
    assert allowed[3].tolist() == [True, True, False, False, False]    # wall band
    assert allowed[4].tolist() == [False, False, False, True, False]   # inside, centre 0.85
    assert allowed[5].tolist() == [True, False, False, False, False]   # centre 1.35: outside
    # The centre rule alone: the straddling cell's centre (0.75) is outside, so it is floor.
    assert truth.centre_allowed[2].tolist() == [True, False, False, False, False]
    gone = cell_truth(cells, 0.1, [placed("chair", (1.0, 1.0), (0.45, 0.45), present=False)],
                      NAMES, ROOM)
    assert gone.allowed[0].tolist() == [True, False, False, False, False]


class FakeMap:
    """Fixed cell embeddings: the cosine of cell i to a query is E_i . q."""

    def __init__(self, cells: np.ndarray, embeddings: np.ndarray,
                 confidence: np.ndarray) -> None:
        self.cells, self.embeddings, self.confidence = cells, embeddings, confidence

    def scores(self, text_embedding: np.ndarray, memory: str,
               now_s: float | None = None) -> CellScores:
        cosine = self.embeddings @ text_embedding
        ones = np.ones(len(cosine))
        return CellScores(self.cells, cosine, ones, self.confidence, cosine,
                          np.maximum(cosine, 0), 0.1)


def test_precision_recall_of_a_fabricated_layer() -> None:
    classes = np.eye(len(NAMES), dtype=np.float32)
    cells = np.array([[9, 9], [5, 5], [7, 10], [0, 5], [9, 10]])
    best = [CHAIR, FLOOR, FLOOR, WALL, WALL]
    embeddings = classes[best] * 0.9 + 0.02
    fake = FakeMap(cells, embeddings, np.array([0.9, 0.8, 0.7, 0.6, 0.5]))
    found = best_classes(fake, "ltm", classes)
    assert found.best.tolist() == best
    assert found.confidence.tolist() == pytest.approx([0.9, 0.8, 0.7, 0.6, 0.5])
    truth = cell_truth(found.cells, 0.1, [CHAIR_OBJ], NAMES, ROOM)
    footprint = {cell: {CHAIR} for cell in object_cells(CHAIR_OBJ, 0.1)}
    assert len(footprint) == 16  # centres 0.85 .. 1.15 in x and y
    precision, centre, recall = precision_recall(found, truth, footprint)
    # The wall-best cell (9, 10) lies under the chair: the only wrong one.
    assert precision == pytest.approx(4 / 5)
    assert centre == pytest.approx(4 / 5)
    assert recall == pytest.approx(1 / 16)
    empty = BestClasses(np.zeros((0, 2), np.int64), np.zeros(0, np.int64), np.zeros(0))
    assert precision_recall(empty, cell_truth(empty.cells, 0.1, [], NAMES, ROOM),
                            footprint) == (None, None, 0.0)


# ---------------------------------------------------------------------------------------------
# Baselines by hand.


def test_frame_cell_sums_adds_point_embeddings_per_cell() -> None:
    frame = ProjectedFrame(
        stamp_s=0.0, cells=np.array([[0, 0], [0, 0], [1, 0], [0, 0]]),
        pair=np.array([0, 1, 1, 1]), confidence=np.ones(4),
        pair_embeddings=np.array([[1.0, 0.0], [0.0, 1.0]], np.float32),
        camera_xy_m=np.zeros(2))
    cells, sums, points = frame_cell_sums(frame)
    assert cells.tolist() == [[0, 0], [1, 0]]
    assert sums.tolist() == [[1.0, 2.0], [0.0, 1.0]]
    assert points.tolist() == [3, 1]


def _flat_frame() -> tuple[Intrinsics, np.ndarray, np.ndarray, TileLayout, MappingConfig]:
    """A camera 1 m above the floor looking straight down; one tile per scale."""
    config = MappingConfig(tiling=TilingConfig(coarse=TileScale("coarse", 1, 1, 0.6),
                                               fine=TileScale("fine", 1, 1, 1.0)))
    intrinsics = Intrinsics(fx=20.0, fy=20.0, cx=7.5, cy=7.5, width=16, height=16)
    depth = np.ones((16, 16), np.float32)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical z down, x along map x
    pose[2, 3] = 1.0
    layout = TileLayout.from_config(config.tiling, 16, 16)
    return intrinsics, depth, pose, layout, config


def test_mean_baseline_averages_and_latest_baseline_keeps_the_last() -> None:
    intrinsics, depth, pose, layout, config = _flat_frame()
    e1, e2 = np.eye(3, dtype=np.float32)[:2]
    maps = {"mean": MeanMap(config, 3), "latest": LatestMap(config, 3)}
    for semantic_map in maps.values():
        semantic_map.set_map_T_odom("rover0", np.eye(4))
        for stamp, e in ((0.0, e1), (1.0, e2)):
            semantic_map.integrate("rover0", stamp, depth, intrinsics, pose,
                                   np.stack([e, e]), layout)
    mean_e1 = maps["mean"].scores(e1, "ltm")
    # Every cell saw the same points twice: once e1, once e2, so its mean is (e1 + e2) / 2.
    assert len(mean_e1) > 0
    assert np.allclose(mean_e1.cosine, 1 / math.sqrt(2))
    assert np.allclose(maps["mean"].scores(e2, "stm").heat, 1 / math.sqrt(2))
    assert np.all(mean_e1.confidence == 1.0) and np.all(mean_e1.coherence == 1.0)
    assert np.allclose(maps["latest"].scores(e2, "fused").cosine, 1.0)
    assert np.allclose(maps["latest"].scores(e1, "ltm").cosine, 0.0)
    assert maps["latest"].query(e2, "ltm", top_k=1).targets[0].score == pytest.approx(1.0)


def test_baselines_compose_rovers_in_the_map_frame() -> None:
    intrinsics, depth, pose, layout, config = _flat_frame()
    e1, e2 = np.eye(3, dtype=np.float32)[:2]
    for kind, expected in ((MeanMap, 1 / math.sqrt(2)), (LatestMap, 0.0)):
        semantic_map = kind(config, 3)
        # rover1's odom sits 10 m away in the map, but it drove to the same map place.
        moved = np.eye(4)
        moved[0, 3] = 10.0
        semantic_map.set_map_T_odom("rover1", moved)
        back = pose.copy()
        back[0, 3] -= 10.0
        semantic_map.integrate("rover0", 0.0, depth, intrinsics, pose, np.stack([e1, e1]), layout)
        semantic_map.integrate("rover1", 1.0, depth, intrinsics, back, np.stack([e2, e2]), layout)
        scores = semantic_map.scores(e1, "ltm")
        assert len(scores) == len(semantic_map.track("rover0").live.layers["map"])  # one each
        assert np.allclose(scores.cosine, expected)


# ---------------------------------------------------------------------------------------------
# Tables and the README.


def test_update_readme_table_replaces_only_between_the_markers(tmp_path) -> None:
    start, end = TABLE_MARKERS
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{start}\nold\n{end}\noutro\n", "utf-8")
    row = {"scenario": "s", "fusion": "mean", "ltm_top1": 0.5, "stm_top1": None, "ltm_ap": 0.25,
           "ltm_precision": 1.0, "ltm_recall": 0.125, "transient_promotions": 0,
           "adaptation_frames": 12, "adaptation_views": 3, "ltm_ece": 0.0, "seconds": 12.34}
    table = markdown_table([row])
    update_readme_table(readme, table=table)
    text = readme.read_text("utf-8")
    assert text == f"intro\n{start}\n{table}\n{end}\noutro\n"
    assert "| s | mean | 0.50 | - | 0.25 | 1.00 | 0.12 | 0 | 12 (3) | 0.00 | 12.3 |" in table
    (tmp_path / "bare.md").write_text("no markers\n", "utf-8")
    with pytest.raises(EvaluationError):
        update_readme_table(tmp_path / "bare.md", table=table)


# ---------------------------------------------------------------------------------------------
# End to end.


def _check_ranges(result: dict) -> None:
    for memory in ("stm", "ltm", "fused"):
        figures = result[memory]
        for key in ("top1_success", "heatmap_ap", "precision", "precision_centre", "recall",
                    "calibration_ece"):
            value = figures[key]
            assert value is None or 0.0 <= value <= 1.0, (memory, key, value)
        assert figures["queries_scored"] == 4
        assert figures["adaptation_frames"] is None  # small-clean moves nothing
    assert result["transient_promotions"] == 0
    assert result["frames"] == 30
    assert result["seconds"] > 0
    assert len(result["queries"]) == 4


@pytest.fixture(scope="module")
def small_clean_runs() -> dict[str, dict]:
    return {fusion: run_eval("small-clean", fusion, max_frames=30) for fusion in FUSIONS}


def test_run_eval_end_to_end_on_a_short_small_clean(small_clean_runs) -> None:
    for fusion, result in small_clean_runs.items():
        assert result["fusion"] == fusion and result["scenario"] == "small-clean"
        for key in ("stm", "ltm", "fused", "ltm_precision", "ltm_recall",
                    "transient_promotions", "adaptation_frames", "adaptation_views",
                    "frames", "seconds", "config", "timing_s"):
            assert key in result
        assert result["config"] == MappingConfig().to_dict()
        _check_ranges(result)
    # A baseline's one map answers every memory.
    mean = small_clean_runs["mean"]
    assert mean["stm"] == mean["ltm"] == mean["fused"]
    # 30 clean frames put the right object at the STM's top-1 for some of the queries.
    assert small_clean_runs["crossmaps"]["stm"]["top1_success"] > 0


def test_run_eval_rejects_unknown_fusions() -> None:
    with pytest.raises(EvaluationError):
        run_eval("small-clean", "median", max_frames=1)
