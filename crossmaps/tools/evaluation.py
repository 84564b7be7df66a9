"""The evaluation harness: simulated scenarios, oracle tiles, a map, and figures against truth.

`run_eval` drives every frame of a shipped (or given) scenario through the label-oracle encoder
(label noise from the scenario, seed = scenario seed + rover index) into a map: CrossMaps'
`FleetMap` or a baseline from `services/mapper/baselines.py` (`mean`, `latest`), all fed the same
projected points. Rover i is "rover{i}", placed by `initial_map_T_odom` and corrected by every
loop closure. It then scores the scenario's queries (embedded by the oracle's text model)
against the ground truth the simulator knows. Per memory (`stm`, `ltm`, `fused`; a baseline
answers all three with its one map):

- `top1_success`: fraction of the scorable queries whose top-1 target (`query(..., top_k=1)`)
  lies within 0.5 m of the footprint of an instance of the right class where it stands at the end
  of the run. A query is scorable when an instance of its class is present at the end (a
  transient's query is not: the transient figures below judge those);
- `heatmap_ap`: mean over scorable queries of the average precision of H over the cells the
  memory scored, with the class's footprint cells at the end as positives (0 where none of them
  was observed);
- `precision`, `recall`: a cell's best class is the argmax of its cosine against the text
  embeddings of every scenario class (floor, wall and ceiling included). Precision is the fraction
  of the memory's cells whose best class is a true class of the cell; recall is the fraction of
  the footprint cells of the objects present at the end that the memory holds with a best class
  of an object standing there. True classes of a cell (see `cell_truth`): the class of an object
  whose footprint holds the cell centre (or which stands in the cell), else floor; a cell that
  straddles a footprint's edge sees both the object's sides and the floor, so either counts;
  a cell within 1.5 cells of the room's border (or outside it) is a wall cell, where wall and
  floor both count. The ceiling is never a true class of a top-down cell. `precision_centre`
  applies the centre rule alone (no edge leniency) for comparison;
- `calibration_ece`: expected calibration error (10 equal bins) of cell confidence as the
  probability that the cell's best class is a true class (confidence of the best class's score);
- `landmark_error_m`: per query, the median distance from the memory's evidence of its class
  (the cells whose best class it is) to the nearest cell of that class's footprint at the end
  (`landmark_error_m`); per memory, the median over the evidence of every scorable query's
  class together: how far a wrong placement (drift, corrections) put the evidence from the
  objects (label noise adds evidence anywhere, so it is not 0 on a perfect odometer);
- `adaptation_frames`: frames fused since a move event until the memory's top-1 for the moved
  class first lies within 0.5 m of its new footprint (null: never, or no event);
  `adaptation_views` counts only the frames among those in which the moved class was in view
  (no map can know of a move before it sees the object again). Over several events, the slowest.

An `absent` query (a class not in the scenario) is never scorable: its details (the top-1's
`top1_score` and `top1_confidence`, recorded for every query, and the LTM top-1's
`top1_agreement` with the negative phrases at the target's cell direction,
`shared/negatives.py`, as the query service computes it) feed the target calibration
(`crossmaps.tools.suite`).

Top level: `ltm_precision`, `ltm_recall` (the LTM's), `transient_promotions` (LTM cells under a
transient object's footprint whose best class is that transient's class, at the end),
`ltm_stale_after_move` (the fraction of moved or removed objects whose old place still answers
their class in the LTM at the end, `stale_after_move`; None without such events), with its
`stale_after_move` and `moved_or_removed` counts,
`adaptation_frames` and `adaptation_views` (the STM's), `frames`, `seconds` (wall time of the
run, the one-time text model load excluded; a run on a shared `stream` adds the stream's own
render and encode time, so it reads as a standalone run), `timing_s` (where the time went),
`fusion`, `scenario`, `rovers`, `config`, `landmark_error_m` (the LTM's), and per query the
details behind the figures. Corrections are applied as the mapper applies them: a loop
closure's map <- odom from the closure's stamp on, its trajectory re-anchoring the submaps it
spans (`apply_corrections`); the baselines get the same submaps and corrections, so the table
compares fusion rules, not geometry.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.encoder.embedder import FrameForEncoding
from crossmaps.services.encoder.oracle import (
    LabelOracleEmbedder,
    class_embeddings,
    class_phrase,
    negative_phrase_embeddings,
)
from crossmaps.services.mapper import scoring
from crossmaps.services.mapper.baselines import BASELINES
from crossmaps.services.mapper.cells import pack_cells
from crossmaps.services.mapper.fleet import MEMORIES, FleetMap, QueryResult
from crossmaps.shared import negatives
from crossmaps.shared.config import MappingConfig, TileScale, TilingConfig
from crossmaps.shared.geometry import Intrinsics, cell_centre, cell_of
from crossmaps.shared.negatives import NEGATIVE_PHRASES
from crossmaps.shared.progress import QUIET_ENV
from crossmaps.shared.progress import progress as progress_bar
from crossmaps.shared.sim.scenario import (
    ROOM_CLASSES,
    PlacedObject,
    Scenario,
    load_scenario,
    shipped_scenarios,
)
from crossmaps.shared.sim.vocabulary import VOCABULARY
from crossmaps.shared.sim.world import SimWorld
from crossmaps.shared.threads import one_thread_numerics
from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)

FUSIONS: tuple[str, ...] = ("crossmaps", *BASELINES)
TOP1_RADIUS_M = 0.5
"""A target this close to a right footprint (or a moved object's new one) is a success."""
ECE_BINS = 10
MIN_VIEW_PIXELS = 20
"""A frame with this many pixels of a moved object's class has it in view."""
WALL_BAND_CELLS = 1.5
"""Cells whose centre lies within this many cells of the room's border are wall cells."""
TABLE_MARKERS = ("<!-- eval-table -->", "<!-- /eval-table -->")


class EvaluationError(ValueError):
    """An evaluation that cannot run as asked (unknown fusion, mismatched stream, ...)."""


class SemanticMap(Protocol):
    """What the harness needs of a map: `FleetMap` and the baselines all provide it."""

    def set_map_T_odom(self, rover_id: str, map_T_odom: NDArray[np.floating]) -> None: ...

    def correct(self, rover_id: str, map_T_odom: NDArray[np.floating],
                applies_from_s: float | None = None, stamp_s: float = -math.inf) -> None: ...

    def correct_trajectory(self, rover_id: str, stamps_s: Sequence[float],
                           map_T_odom: Sequence[NDArray[np.floating]], stamp_s: float) -> int: ...

    def integrate(self, rover_id: str, stamp_s: float, depth_m: NDArray[np.float32],
                  intrinsics: Intrinsics, odom_T_camera: NDArray[np.floating],
                  tile_embeddings: NDArray[np.floating], layout: TileLayout) -> int: ...

    def scores(self, text_embedding: NDArray[np.floating], memory: str,
               now_s: float | None = None) -> scoring.CellScores: ...

    def query(self, text_embedding: NDArray[np.floating], memory: str = "ltm",
              top_k: int | None = None, region_m: tuple[float, float, float, float] | None = None,
              now_s: float | None = None) -> QueryResult: ...

    def directions(self, cells: NDArray[np.int64], memory: str,
                   text_embedding: NDArray[np.floating], now_s: float | None = None
                   ) -> NDArray[np.float32]: ...


def make_map(fusion: str, config: MappingConfig, dim: int) -> SemanticMap:
    """An empty map fused by `fusion` (crossmaps, mean or latest)."""
    if fusion == "crossmaps":
        return FleetMap(config, dim)
    if fusion in BASELINES:
        return BASELINES[fusion](config, dim)
    raise EvaluationError(f"unknown fusion {fusion!r}; expected one of {', '.join(FUSIONS)}")


# ---------------------------------------------------------------------------------------------
# Metrics: plain functions over arrays.


def average_precision(scores: NDArray[np.floating], positive: NDArray[np.bool_]) -> float:
    """Average precision of a ranking by `scores` (higher first) against boolean labels.

    The area under the step precision-recall curve, sum_n (R_n - R_{n-1}) P_n, with tied scores
    taken as one threshold (so the order within a tie never matters). 0 without positives.
    """
    s = np.asarray(scores, np.float64).reshape(-1)
    pos = np.asarray(positive, bool).reshape(-1)
    if s.shape != pos.shape:
        raise ValueError("scores and labels must have the same length")
    total = int(pos.sum())
    if total == 0:
        return 0.0
    order = np.argsort(-s, kind="stable")
    s, pos = s[order], pos[order]
    tp = np.cumsum(pos)
    last_of_tie = np.r_[s[1:] != s[:-1], True]
    tp = tp[last_of_tie]
    seen = np.flatnonzero(last_of_tie) + 1
    precision = tp / seen
    recall = tp / total
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def expected_calibration_error(confidence: NDArray[np.floating], correct: NDArray[np.bool_],
                               bins: int = ECE_BINS) -> float | None:
    """sum_b (n_b / N) |accuracy_b - mean confidence_b| over `bins` equal bins of [0, 1]
    (a confidence of exactly 1 falls in the last bin); None without samples."""
    conf = np.clip(np.asarray(confidence, np.float64).reshape(-1), 0.0, 1.0)
    ok = np.asarray(correct, np.float64).reshape(-1)
    if conf.shape != ok.shape:
        raise ValueError("confidence and correctness must have the same length")
    if conf.size == 0:
        return None
    which = np.minimum((conf * bins).astype(np.int64), bins - 1)
    # n_b |acc_b - conf_b| = |sum of correctness - sum of confidence| within bin b.
    gap = np.abs(np.bincount(which, ok, bins) - np.bincount(which, conf, bins))
    return float(gap.sum() / conf.size)


def footprint_distance_m(obj: PlacedObject, x_m: float, y_m: float) -> float:
    """Distance on the floor from (x, y) to the object's footprint (0 inside it)."""
    dx, dy = x_m - obj.centre_m[0], y_m - obj.centre_m[1]
    if obj.shape == "cylinder":
        return max(0.0, math.hypot(dx, dy) - obj.size_m[0] / 2.0)
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    local_x, local_y = c * dx + s * dy, -s * dx + c * dy
    return math.hypot(max(0.0, abs(local_x) - obj.size_m[0] / 2.0),
                      max(0.0, abs(local_y) - obj.size_m[1] / 2.0))


def target_distance_m(target: scoring.Target | None, objects: Iterable[PlacedObject],
                      class_name: str) -> float | None:
    """Distance from a target to the nearest present instance of a class (None: no target or
    no such instance)."""
    if target is None:
        return None
    distances = [footprint_distance_m(o, target.x_m, target.y_m)
                 for o in objects if o.present and o.class_name == class_name]
    return min(distances) if distances else None


def object_cells(obj: PlacedObject, resolution_m: float) -> set[tuple[int, int]]:
    """Cells under one object, by `SimWorld.class_footprint`'s rule: cells whose centre lies in
    the footprint, plus the cell holding the object's centre."""
    xmin, ymin, xmax, ymax = obj.footprint_bounds()
    ix = np.arange(math.floor(xmin / resolution_m), math.floor(xmax / resolution_m) + 1)
    iy = np.arange(math.floor(ymin / resolution_m), math.floor(ymax / resolution_m) + 1)
    gx, gy = np.meshgrid(ix, iy, indexing="ij")
    inside = obj.footprint_contains((gx + 0.5) * resolution_m, (gy + 0.5) * resolution_m)
    cells = set(zip(gx[inside].tolist(), gy[inside].tolist(), strict=True))
    cells.add((math.floor(obj.centre_m[0] / resolution_m),
               math.floor(obj.centre_m[1] / resolution_m)))
    return cells


@dataclass(frozen=True)
class CellTruth:
    """Which classes count as right for each of N cells (columns in `class_names` order)."""

    class_names: tuple[str, ...]
    allowed: NDArray[np.bool_]
    """(N, K): the cell's true classes, edge cells accepting the object and the floor."""
    centre_allowed: NDArray[np.bool_]
    """(N, K): the centre rule alone (object whose footprint holds the centre, else floor)."""


_EDGE_SAMPLES = np.array([-0.49, 0.0, 0.49])
"""Sample offsets (in cells) at which a cell is tested against a footprint, corners included."""


def cell_truth(cells: NDArray[np.int64], resolution_m: float, objects: Sequence[PlacedObject],
               class_names: Sequence[str], room_size_m: tuple[float, float]) -> CellTruth:
    """The true classes of map cells given the objects standing at the end (see module doc)."""
    names = tuple(class_names)
    index = {name: k for k, name in enumerate(names)}
    n = cells.shape[0]
    allowed = np.zeros((n, len(names)), bool)
    centre_allowed = np.zeros((n, len(names)), bool)
    centre = cell_centre(cells, resolution_m)
    covered = np.zeros(n, bool)
    centre_covered = np.zeros(n, bool)
    offsets = np.stack(np.meshgrid(_EDGE_SAMPLES, _EDGE_SAMPLES), -1).reshape(-1, 2)
    samples = centre[:, None, :] + offsets[None] * resolution_m
    for obj in objects:
        if not obj.present:
            continue
        k = index[obj.class_name]
        own = np.all(cells == np.floor(np.asarray(obj.centre_m) / resolution_m), axis=1)
        at_centre = obj.footprint_contains(centre[:, 0], centre[:, 1]) | own
        inside = obj.footprint_contains(samples[..., 0], samples[..., 1])
        allowed[:, k] |= at_centre | inside.any(axis=1)
        centre_allowed[:, k] |= at_centre
        covered |= inside.all(axis=1)
        centre_covered |= at_centre
    floor, wall = index[ROOM_CLASSES[0]], index[ROOM_CLASSES[1]]
    allowed[:, floor] = ~covered
    centre_allowed[:, floor] = ~centre_covered
    band = WALL_BAND_CELLS * resolution_m
    width, height = room_size_m
    near_wall = ((centre[:, 0] < band) | (centre[:, 1] < band)
                 | (centre[:, 0] > width - band) | (centre[:, 1] > height - band))
    for table in (allowed, centre_allowed):
        table[near_wall, wall] = True
        table[near_wall, floor] = True
    return CellTruth(names, allowed, centre_allowed)


@dataclass(frozen=True)
class BestClasses:
    """Per scored cell of one memory: its best-matching class and that score's confidence."""

    cells: NDArray[np.int64]
    best: NDArray[np.int64]
    confidence: NDArray[np.float64]


def best_classes(semantic_map: SemanticMap, memory: str,
                 class_vectors: NDArray[np.float32]) -> BestClasses:
    """Argmax over classes of each cell's cosine, scoring the memory once per class text."""
    cells: NDArray[np.int64] | None = None
    cosines, confidences = [], []
    for vector in class_vectors:
        scores = semantic_map.scores(vector, memory)
        if cells is None:
            cells = scores.cells
        elif not np.array_equal(cells, scores.cells):
            raise EvaluationError(f"{memory}: cells changed between class queries")
        cosines.append(scores.cosine)
        confidences.append(scores.confidence)
    if cells is None or cells.shape[0] == 0:
        return BestClasses(np.zeros((0, 2), np.int64), np.zeros(0, np.int64), np.zeros(0))
    best = np.argmax(np.stack(cosines), axis=0)
    confidence = np.stack(confidences)[best, np.arange(best.size)]
    return BestClasses(cells, best, confidence)


def precision_recall(found: BestClasses, truth: CellTruth,
                     footprint: Mapping[tuple[int, int], set[int]]
                     ) -> tuple[float | None, float | None, float | None]:
    """(precision, centre-rule precision, recall) of a memory's cells; None where undefined.

    `footprint` maps every object-footprint cell to the class indices standing there: recall
    counts those the memory holds with one of them as its best class.
    """
    n = found.cells.shape[0]
    rows = np.arange(n)
    precision = float(truth.allowed[rows, found.best].mean()) if n else None
    centre = float(truth.centre_allowed[rows, found.best].mean()) if n else None
    if not footprint:
        return precision, centre, None
    best_of = dict(zip(map(tuple, found.cells.tolist()), found.best.tolist(), strict=True))
    hits = sum(1 for cell, classes in footprint.items() if best_of.get(cell, -1) in classes)
    return precision, centre, hits / len(footprint)


def evidence_distances_m(cells: NDArray[np.int64], true_cells: Iterable[tuple[int, int]],
                         resolution_m: float) -> NDArray[np.float64] | None:
    """Distance (metres, centre to centre) from each of `cells` to the nearest of `true_cells`:
    0 for evidence on the object, about the drift for evidence a wrong placement put beside
    it. None without evidence or without a true cell."""
    truth = np.asarray(list(true_cells), np.int64).reshape(-1, 2)
    if cells.shape[0] == 0 or truth.shape[0] == 0:
        return None
    nearest = np.full(cells.shape[0], np.inf)
    truth_m = cell_centre(truth, resolution_m)
    for lo in range(0, cells.shape[0], 1024):  # (1024 x T) distances at a time
        part = cell_centre(cells[lo:lo + 1024], resolution_m)
        gaps = np.linalg.norm(part[:, None, :] - truth_m[None, :, :], axis=2)
        nearest[lo:lo + 1024] = gaps.min(axis=1)
    return nearest


def landmark_error_m(cells: NDArray[np.int64], true_cells: Iterable[tuple[int, int]],
                     resolution_m: float) -> float | None:
    """The median of `evidence_distances_m`: how far the evidence of a class lies from it."""
    distances = evidence_distances_m(cells, true_cells, resolution_m)
    return None if distances is None else float(np.median(distances))


def cells_in(cells: NDArray[np.int64], wanted: Iterable[tuple[int, int]]) -> NDArray[np.bool_]:
    """Which of `cells` (N x 2) are in the set `wanted`."""
    wanted = list(wanted)
    if not wanted or cells.shape[0] == 0:
        return np.zeros(cells.shape[0], bool)
    return np.isin(pack_cells(cells), pack_cells(np.asarray(wanted, np.int64).reshape(-1, 2)))


# ---------------------------------------------------------------------------------------------
# The frame stream: rendered and encoded once, fused by any number of maps.


@dataclass(frozen=True)
class EncodedFrame:
    """One rover's frame as the mapper sees it (the class image stays behind in the oracle)."""

    rover_index: int
    stamp_s: float
    depth_m: NDArray[np.float32]
    intrinsics: Intrinsics
    odom_T_camera: NDArray[np.float64]
    correction: NDArray[np.float64] | None
    """map <- odom valid from this frame's stamp on (a loop closure), else None."""
    trajectory: tuple[tuple[float, NDArray[np.float64]], ...] | None
    """(stamp, map <- odom) since the last closure (a loop closure's trajectory), else None."""
    tiles: NDArray[np.float32]
    class_pixels: NDArray[np.int64]
    """Pixels of each scenario class in the frame (to tell when a moved object is in view)."""


@dataclass(frozen=True)
class EncodedStream:
    """Every frame of a scenario run, encoded for one tiling; `steps[seq]` holds each rover's
    frame seq. Re-fusing a stored stream under many configurations skips render and encode."""

    scenario: str
    rovers: int
    coarse: TileScale
    fine: TileScale
    steps: tuple[tuple[EncodedFrame, ...], ...]
    render_s: float
    encode_s: float


def _embedders(spec: Scenario, rovers: int) -> list[LabelOracleEmbedder]:
    return [LabelOracleEmbedder(label_noise=spec.noise.label_noise, seed=spec.seed + i)
            for i in range(rovers)]


def _frame_total(worlds: Sequence[SimWorld], max_frames: int | None) -> int:
    total = min(len(w) for w in worlds)
    if max_frames is not None:
        if max_frames < 1:
            raise EvaluationError("max_frames must be >= 1")
        total = min(total, max_frames)
    return total


def _encoded_steps(worlds: Sequence[SimWorld],
                   embedders: Sequence[LabelOracleEmbedder], layout: TileLayout, total: int,
                   clock: dict[str, float]) -> Iterable[tuple[EncodedFrame, ...]]:
    """Render and encode frame seq of every rover, seq by seq, timing both into `clock`."""
    for seq in range(total):
        step = []
        for i, (world, embedder) in enumerate(zip(worlds, embedders, strict=True)):
            t0 = time.perf_counter()
            frame = world.frame(seq)
            t1 = time.perf_counter()
            tiles = embedder.embed_tiles([FrameForEncoding(
                rgb=frame.rgb, class_image=frame.class_image, class_names=frame.class_names,
                stamp_s=frame.stamp_s)], layout)[0]
            clock["render"] += t1 - t0
            clock["encode"] += time.perf_counter() - t1
            pixels = np.bincount(frame.class_image.reshape(-1),
                                 minlength=len(frame.class_names))
            step.append(EncodedFrame(i, frame.stamp_s, frame.depth_m, frame.intrinsics,
                                     frame.odom_T_camera, frame.correction, frame.trajectory,
                                     tiles, pixels))
        yield tuple(step)


def encode_stream(scenario: str | Scenario, rovers: int | None = None,
                  max_frames: int | None = None,
                  tiling: TilingConfig | None = None) -> EncodedStream:
    """Render and encode a whole run once (for sweeps: `run_eval(..., stream=...)`); `rovers`
    defaults to the scenario's `rover.count`."""
    spec = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    rovers = spec.rover.count if rovers is None else rovers
    tiling = tiling or TilingConfig()
    worlds = [SimWorld(spec, i, rovers) for i in range(rovers)]
    embedders = _embedders(spec, rovers)
    layout = TileLayout.from_config(tiling, spec.camera.width, spec.camera.height)
    clock = {"render": 0.0, "encode": 0.0}
    steps = tuple(_encoded_steps(worlds, embedders, layout, _frame_total(worlds, max_frames),
                                 clock))
    return EncodedStream(spec.name, rovers, tiling.coarse, tiling.fine, steps,
                         clock["render"], clock["encode"])


# ---------------------------------------------------------------------------------------------
# One run.


@dataclass
class _MoveTracker:
    """Frames (and views) since a move event until each memory's top-1 reaches the new place.

    A step counts as a view when some rover's frame shows at least MIN_VIEW_PIXELS of the moved
    object's class: the map cannot know of the move before it sees the object again.
    """

    at_s: float
    placed: PlacedObject
    class_index: int
    query: NDArray[np.float32]
    frames: int = 0
    views: int = 0
    found: dict[str, tuple[int, int]] = field(default_factory=dict)

    def step(self, semantic_map: SemanticMap, step: tuple[EncodedFrame, ...]) -> None:
        if step[0].stamp_s < self.at_s or len(self.found) == len(MEMORIES):
            return
        self.frames += 1
        if any(f.class_pixels[self.class_index] >= MIN_VIEW_PIXELS for f in step):
            self.views += 1
        for memory in MEMORIES:
            if memory in self.found:
                continue
            targets = semantic_map.query(self.query, memory, top_k=1).targets
            if targets and footprint_distance_m(self.placed, targets[0].x_m,
                                                targets[0].y_m) <= TOP1_RADIUS_M:
                self.found[memory] = (self.frames, self.views)

    def result(self, memory: str, which: int) -> int | None:
        """Frames (which=0) or views (which=1) until the memory adapted; None if it never did."""
        got = self.found.get(memory)
        return None if got is None else got[which]


def _combine_adaptation(values: list[int | None]) -> int | None:
    """Over several events: the slowest, None if any never adapted or there was none."""
    if not values or any(v is None for v in values):
        return None
    return max(v for v in values if v is not None)


def run_eval(scenario: str | Scenario, fusion: str = "crossmaps",
             config: MappingConfig | None = None, rovers: int | None = None,
             progress: bool = False, max_frames: int | None = None,
             stream: EncodedStream | None = None) -> dict[str, Any]:
    """Evaluate one fusion on one scenario; a JSON-able dict of figures (see the module doc).

    `max_frames` truncates the run (the end of the run is then the last frame fused); `stream`
    re-fuses a run encoded by `encode_stream` (it must match scenario, rovers and tiling).
    `rovers` defaults to the scenario's `rover.count`.
    """
    config = config or MappingConfig()
    if fusion not in FUSIONS:
        raise EvaluationError(f"unknown fusion {fusion!r}; expected one of {', '.join(FUSIONS)}")
    spec = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    rovers = spec.rover.count if rovers is None else rovers
    if rovers < 1:
        raise EvaluationError("rovers must be >= 1")
    worlds = [SimWorld(spec, i, rovers) for i in range(rovers)]
    embedders = _embedders(spec, rovers)  # loads the text model once per process (not timed)
    started = time.perf_counter()
    clock = {"render": 0.0, "encode": 0.0, "fuse": 0.0, "track": 0.0, "score": 0.0}
    layout = TileLayout.from_config(config.tiling, spec.camera.width, spec.camera.height)
    if stream is not None:
        if (stream.scenario, stream.rovers, stream.coarse, stream.fine) != (
                spec.name, rovers, config.tiling.coarse, config.tiling.fine):
            raise EvaluationError("the stream was encoded for another scenario, fleet or tiling")
        stored = stream.steps if max_frames is None else stream.steps[:max_frames]
        steps: Iterable[tuple[EncodedFrame, ...]] = stored
        total = len(stored)
    else:
        total = _frame_total(worlds, max_frames)
        steps = _encoded_steps(worlds, embedders, layout, total, clock)

    semantic_map = make_map(fusion, config, embedders[0].dim)
    rover_ids = [f"rover{i}" for i in range(rovers)]
    for rover_id, world in zip(rover_ids, worlds, strict=True):
        semantic_map.set_map_T_odom(rover_id, world.initial_map_T_odom)
    query_text = {q.class_name: q.text for q in spec.queries if not q.absent}
    trackers = []
    for event in spec.events:
        text = query_text.get(event.class_name, class_phrase(event.class_name))
        trackers.append(_MoveTracker(
            event.at_s, spec.placed_objects(event.at_s)[event.object_index],
            spec.class_names.index(event.class_name), embedders[0].embed_text([text])[0]))

    bar = progress_bar(total=total, desc=f"{spec.name} {fusion}", unit="step",
                       enabled=True if progress else None)
    frames, end_s = 0, 0.0
    for step in steps:
        t0 = time.perf_counter()
        for frame in step:
            rover_id = rover_ids[frame.rover_index]
            apply_corrections(semantic_map, rover_id, frame)
            semantic_map.integrate(rover_id, frame.stamp_s, frame.depth_m, frame.intrinsics,
                                   frame.odom_T_camera, frame.tiles, layout)
            frames += 1
            end_s = max(end_s, frame.stamp_s)
        t1 = time.perf_counter()
        for tracker in trackers:
            tracker.step(semantic_map, step)
        clock["fuse"] += t1 - t0
        clock["track"] += time.perf_counter() - t1
        bar.update()
    bar.close()

    t0 = time.perf_counter()
    figures = _score(spec, worlds[0], semantic_map, embedders[0], config, end_s, trackers)
    clock["score"] = time.perf_counter() - t0
    seconds = time.perf_counter() - started
    if stream is not None:
        clock["render"], clock["encode"] = stream.render_s, stream.encode_s
        seconds += stream.render_s + stream.encode_s
    logger.info("%s/%s: %d frames in %.1f s", spec.name, fusion, frames, seconds)
    return {
        "scenario": spec.name, "fusion": fusion, "rovers": rovers, "frames": frames,
        "end_s": end_s, "seconds": round(seconds, 3), "stream_cached": stream is not None,
        "timing_s": {k: round(v, 3) for k, v in clock.items()},
        **figures, "config": config.to_dict(),
    }


def apply_corrections(semantic_map: SemanticMap, rover_id: str, frame: EncodedFrame) -> None:
    """A frame's loop closure, as the mapper applies it: a map <- odom from the frame's stamp
    on, or the trajectory since the last closure, both known at the frame's stamp."""
    if frame.correction is not None:
        semantic_map.correct(rover_id, frame.correction, frame.stamp_s, frame.stamp_s)
    if frame.trajectory is not None:
        semantic_map.correct_trajectory(rover_id, [t for t, _ in frame.trajectory],
                                        [pose for _, pose in frame.trajectory], frame.stamp_s)


def _score(spec: Scenario, world: SimWorld, semantic_map: SemanticMap,
           embedder: LabelOracleEmbedder, config: MappingConfig, end_s: float,
           trackers: list[_MoveTracker]) -> dict[str, Any]:
    """Every figure of the run's final map against the truth at end_s."""
    res = config.fusion.resolution_m
    objects = spec.placed_objects(end_s)
    names = spec.class_names
    class_vectors = class_embeddings(names)
    index = {name: k for k, name in enumerate(names)}
    footprint: dict[tuple[int, int], set[int]] = {}
    for obj in objects:
        if obj.present:
            for cell in object_cells(obj, res):
                footprint.setdefault(cell, set()).add(index[obj.class_name])
    query_vectors = embedder.embed_text([q.text for q in spec.queries])
    phrases = negative_phrase_embeddings(contrast_phrases())
    positives = {q.class_name: frozenset() if q.absent
                 else world.class_footprint(q.class_name, end_s, res) for q in spec.queries}

    out: dict[str, Any] = {}
    per_query: list[dict[str, Any]] = [
        {"text": q.text, "class": q.class_name, "absent": q.absent,
         "present_at_end": bool(positives[q.class_name])}
        for q in spec.queries]
    best_by_memory: dict[str, BestClasses] = {}
    for memory in MEMORIES:
        found = best_by_memory[memory] = best_classes(semantic_map, memory, class_vectors)
        truth = cell_truth(found.cells, res, objects, names, spec.world.size_m)
        precision, precision_centre, recall = precision_recall(found, truth, footprint)
        correct = truth.allowed[np.arange(found.best.size), found.best]
        hits, aps, gaps = [], [], []
        for q, vector, detail in zip(spec.queries, query_vectors, per_query, strict=True):
            evidence = (found.cells[:0] if q.absent
                        else found.cells[found.best == index[q.class_name]])
            distances = evidence_distances_m(evidence, positives[q.class_name], res)
            error = None if distances is None else float(np.median(distances))
            result = semantic_map.query(vector, memory, top_k=1)
            target = result.targets[0] if result.targets else None
            distance = target_distance_m(target, objects, q.class_name)
            ap = average_precision(result.scores.heat,
                                   cells_in(result.scores.cells, positives[q.class_name]))
            agreement = None
            if memory == "ltm" and target is not None:
                cell = cell_of(np.array([[target.x_m, target.y_m]]), res)
                agreement = negatives.agreement(
                    vector, semantic_map.directions(cell, memory, vector)[0], phrases)
            detail[memory] = {
                "top1_xy_m": None if target is None else [round(target.x_m, 3),
                                                          round(target.y_m, 3)],
                "top1_score": None if target is None else round(target.score, 5),
                "top1_confidence": None if target is None else round(target.confidence, 5),
                "top1_agreement": None if agreement is None else round(agreement, 5),
                "distance_m": None if distance is None else round(distance, 3),
                "ap": round(ap, 4),
                "landmark_error_m": None if error is None else round(error, 3),
            }
            if detail["present_at_end"]:
                hits.append(distance is not None and distance <= TOP1_RADIUS_M)
                aps.append(ap)
                if distances is not None:
                    gaps.append(distances)
        out[memory] = {
            "top1_success": float(np.mean(hits)) if hits else None,
            "heatmap_ap": float(np.mean(aps)) if aps else None,
            "precision": precision,
            "precision_centre": precision_centre,
            "recall": recall,
            "calibration_ece": expected_calibration_error(found.confidence, correct),
            "adaptation_frames": _combine_adaptation([t.result(memory, 0) for t in trackers]),
            "adaptation_views": _combine_adaptation([t.result(memory, 1) for t in trackers]),
            "landmark_error_m": float(np.median(np.concatenate(gaps))) if gaps else None,
            "cells": int(found.cells.shape[0]),
            "queries_scored": len(hits),
        }
    ltm = best_by_memory["ltm"]
    transient = 0
    for i, spec_obj in enumerate(spec.objects):
        if spec_obj.transient is None:
            continue
        placed = spec.placed_objects(spec_obj.transient.from_s)[i]
        under = cells_in(ltm.cells, object_cells(placed, res))
        transient += int(np.sum(ltm.best[under] == index[placed.class_name]))
    stale = stale_after_move(spec, ltm, res, end_s)
    out.update({
        "ltm_stale_after_move": None if not stale else sum(stale) / len(stale),
        "moved_or_removed": len(stale), "stale_after_move": sum(stale),
        "ltm_precision": out["ltm"]["precision"],
        "ltm_recall": out["ltm"]["recall"],
        "landmark_error_m": out["ltm"]["landmark_error_m"],
        "transient_promotions": transient,
        "adaptation_frames": out["stm"]["adaptation_frames"],
        "adaptation_views": out["stm"]["adaptation_views"],
        "queries": per_query,
    })
    return out


GENERAL_PHRASES_ENV = "CROSSMAPS_EVAL_GENERAL_PHRASES"
"""Set (to anything): targets are contrasted with `general_phrases()` alone, to measure what
the phrases that name the simulator's classes bring (`crossmaps eval --general-phrases`)."""


def simulator_overlap(phrases: Sequence[str] = NEGATIVE_PHRASES) -> list[str]:
    """The phrases that name a class of the simulator: a vocabulary class (or floor, wall,
    ceiling) with its article, or one of a class's paraphrased queries."""
    names = {e.name for e in VOCABULARY} | set(ROOM_CLASSES)
    queries = {text for e in VOCABULARY for text in e.queries}
    return [p for p in phrases
            if re.sub(r"^(a|an|the) ", "", p) in names or p in queries]


def general_phrases() -> tuple[str, ...]:
    """`NEGATIVE_PHRASES` less `simulator_overlap`."""
    named = set(simulator_overlap())
    return tuple(p for p in NEGATIVE_PHRASES if p not in named)


def contrast_phrases() -> tuple[str, ...]:
    """The phrases this process contrasts targets with (see GENERAL_PHRASES_ENV)."""
    return general_phrases() if os.environ.get(GENERAL_PHRASES_ENV) else NEGATIVE_PHRASES


def stale_after_move(spec: Scenario, found: BestClasses, resolution_m: float,
                     end_s: float) -> list[bool]:
    """Per move or removal that happened by end_s (in event order, moves first): whether the
    memory's cells still answer the object's class at its old place, i.e. some cell under its
    footprint before the event, and not under an instance of that class standing there at the
    end, has that class as its best class."""
    names = spec.class_names
    at_end = spec.placed_objects(end_s)
    out = []
    for event in [*spec.events, *spec.removals]:
        if event.at_s > end_s:
            continue
        before = spec.placed_objects(math.nextafter(event.at_s, -math.inf))[event.object_index]
        old = object_cells(before, resolution_m)
        for obj in at_end:
            if obj.present and obj.class_name == event.class_name:
                old -= object_cells(obj, resolution_m)
        under = cells_in(found.cells, old)
        out.append(bool(np.any(found.best[under] == names.index(event.class_name))))
    return out


# ---------------------------------------------------------------------------------------------
# Tables, the README and sweeps.


def headline(result: Mapping[str, Any]) -> dict[str, Any]:
    """The figures a table shows, from one `run_eval` result."""
    return {
        "scenario": result["scenario"], "fusion": result["fusion"],
        "ltm_top1": result["ltm"]["top1_success"], "stm_top1": result["stm"]["top1_success"],
        "ltm_ap": result["ltm"]["heatmap_ap"], "ltm_precision": result["ltm_precision"],
        "ltm_recall": result["ltm_recall"],
        "transient_promotions": result["transient_promotions"],
        "moved_or_removed": result["moved_or_removed"],
        "stale_after_move": result["stale_after_move"],
        "adaptation_frames": result["adaptation_frames"],
        "adaptation_views": result["adaptation_views"],
        "ltm_ece": result["ltm"]["calibration_ece"], "seconds": result["seconds"],
    }


_COLUMNS = (("scenario", "scenario"), ("fusion", "fusion"), ("ltm_top1", "LTM top-1"),
            ("stm_top1", "STM top-1"), ("ltm_ap", "heatmap AP (LTM)"),
            ("ltm_precision", "LTM precision"), ("ltm_recall", "LTM recall"),
            ("transient_promotions", "transient promotions"),
            ("adaptation", "adaptation frames (views)"), ("ltm_ece", "ECE (LTM)"),
            ("seconds", "seconds"))


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.1f}" if value >= 10 else f"{value:.2f}"
    return str(value)


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A Markdown table of `headline` rows."""
    lines = ["| " + " | ".join(title for _, title in _COLUMNS) + " |",
             "|" + "|".join(" --- " for _ in _COLUMNS) + "|"]
    for row in rows:
        cells = []
        for key, _ in _COLUMNS:
            if key == "adaptation":
                frames, views = row["adaptation_frames"], row["adaptation_views"]
                cells.append("-" if frames is None else f"{frames} ({views})")
            else:
                cells.append(_cell(row[key]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


EVALUATION_SCENARIOS = ("small-clean", "office-noisy", "dynamic", "loop-closure",
                        "loop-closure-path")
"""The scenarios of the README's table (fleet-bench is a load, not an evaluation)."""


def eval_table(scenarios: list[str] | None = None, config: MappingConfig | None = None,
               progress: bool = False) -> str:
    """Run crossmaps, mean and latest on each scenario (the evaluation scenarios by default) and
    return the Markdown table of their headline figures. Each scenario is rendered and encoded
    once."""
    config = config or MappingConfig()
    rows = []
    for name in scenarios or list(EVALUATION_SCENARIOS):
        stream = encode_stream(name, tiling=config.tiling)
        for fusion in FUSIONS:
            result = run_eval(name, fusion, config, progress=progress, stream=stream)
            rows.append(headline(result))
    return markdown_table(rows)


def update_readme_table(readme_path: str | Path, scenarios: list[str] | None = None,
                        table: str | None = None) -> str:
    """Replace the text between the README's `<!-- eval-table -->` markers with a fresh
    `eval_table` (or the `table` given); returns the table."""
    path = Path(readme_path)
    text = path.read_text("utf-8")
    start, end = TABLE_MARKERS
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.DOTALL)
    if not pattern.search(text):
        raise EvaluationError(f"{path} has no {start} ... {end} markers")
    table = eval_table(scenarios) if table is None else table
    path.write_text(pattern.sub(lambda _: f"{start}\n{table}\n{end}", text, count=1), "utf-8")
    return table


def sweep(variants: Mapping[str, Mapping[str, Mapping[str, Any]]],
          scenarios: Sequence[str | Scenario] = ("office-noisy", "dynamic"),
          base: MappingConfig | None = None, progress: bool = False) -> list[dict[str, Any]]:
    """CrossMaps under named config variants (`{"gate 0.3": {"fusion": {"gate_cos_min": 0.3}}}`,
    applied with `MappingConfig.replace` on `base`), one headline row per variant and scenario.
    Each scenario is rendered and encoded once per tiling and re-fused for every variant."""
    base = base or MappingConfig()
    rows = []
    for name in scenarios:
        streams: dict[tuple[TileScale, TileScale], EncodedStream] = {}
        for label, changes in variants.items():
            config = base.replace(**changes) if changes else base
            key = (config.tiling.coarse, config.tiling.fine)
            if key not in streams:
                streams[key] = encode_stream(name, tiling=config.tiling)
            result = run_eval(name, "crossmaps", config, progress=progress, stream=streams[key])
            rows.append({"variant": label, **headline(result)})
    return rows


def main(argv: list[str] | None = None) -> int:
    """`crossmaps eval`: one run as JSON, the whole table, or the README's table rewritten
    (`crossmaps eval --suite` is `crossmaps.tools.suite.main`)."""
    parser = argparse.ArgumentParser(prog="crossmaps eval", description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="office-noisy",
                        help=f"shipped name ({', '.join(shipped_scenarios())}) or a TOML path")
    parser.add_argument("--fusion", choices=FUSIONS, default="crossmaps")
    parser.add_argument("--rovers", type=int, default=None,
                        help="rovers of the fleet (default: the scenario's rover.count)")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--progress", action="store_true",
                        help="a progress bar even where stderr is not a terminal")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print JSON (the default output)")
    parser.add_argument("--table", action="store_true",
                        help="run all fusions on all shipped scenarios; print the Markdown table")
    parser.add_argument("--update-readme", metavar="README", default=None,
                        help="rewrite the table between the README's eval-table markers")
    args = parser.parse_args(argv)
    if args.quiet:
        os.environ[QUIET_ENV] = "1"
    one_thread_numerics()  # as the mapper's process does (fusion 35x faster on a busy host)
    if args.update_readme:
        print(update_readme_table(args.update_readme))
    elif args.table:
        print(eval_table(progress=args.progress))
    else:
        result = run_eval(args.scenario, args.fusion, rovers=args.rovers, progress=args.progress,
                          max_frames=args.max_frames)
        print(json.dumps(result, sort_keys=True))
    return 0


def replace_between_markers(readme_path: str | Path, markers: tuple[str, str],
                            text: str) -> None:
    """Replace what lies between a README's two marker lines with `text`."""
    path = Path(readme_path)
    content = path.read_text("utf-8")
    start, end = markers
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.DOTALL)
    if not pattern.search(content):
        raise EvaluationError(f"{path} has no {start} ... {end} markers")
    path.write_text(pattern.sub(lambda _: f"{start}\n{text}\n{end}", content, count=1),
                    "utf-8")


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: "
                        "%(message)s")
    sys.exit(main())
