"""One shared map for a fleet: per-rover layers in each rover's odom frame, composed in `map`.

Design. Every rover's evidence is fused into layers (an STM and an LTM) kept in that rover's own
odom frame, where its poses are continuous (REP 105). The rover's map <- odom transform, from
configuration or from SLAM's correction messages, only places those layers in the map frame. A
loop closure therefore changes one 4x4 matrix, not the evidence: queries compose the layers
through the current transforms, so they reflect a correction at once, nothing is re-encoded or
re-fused, and LTM landmarks (kept in the same odom frame) move with the rover that saw them.
Where rovers' layers overlap, their accumulators add exactly in the composed view, and promotion
counts the viewpoints and weight of every rover that saw a cell.

The authors warp one grid with the latest transform; here each rover's evidence moves with its
own correction and nothing is resampled in storage, so repeated corrections never blur the map.
"""

from __future__ import annotations

import logging
import math
from concurrent.futures import Executor
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper import rules, scoring
from crossmaps.services.mapper.cells import CellLayer
from crossmaps.services.mapper.fusion import (
    FusionResult,
    ProjectedFrame,
    fuse_frame,
    project_frame,
    promote,
)
from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import Intrinsics, cell_centre, cell_of, validate_pose, yaw_of
from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)

MEMORIES = ("stm", "ltm", "fused")


@dataclass
class RoverState:
    """A rover's layers and its place in the map frame."""

    rover_id: str
    stm: CellLayer
    ltm: CellLayer
    map_T_odom: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    frames_fused: int = 0
    last_stamp_s: float = -math.inf


@dataclass(frozen=True)
class QueryResult:
    memory: str
    scores: scoring.CellScores
    targets: list[scoring.Target]


class FleetMap:
    """The shared semantic map of every rover, with STM and LTM per rover."""

    def __init__(self, config: MappingConfig, dim: int) -> None:
        self.config = config
        self.dim = dim
        self.rovers: dict[str, RoverState] = {}
        self.last_update_s: float = -math.inf
        """Latest sensor stamp fused by any rover."""
        self._score_caches = {memory: scoring.ScoringCache() for memory in ("stm", "ltm")}
        """Per memory, what the last pass left for the next (see `scoring.ScoringCache`)."""

    def rover(self, rover_id: str) -> RoverState:
        state = self.rovers.get(rover_id)
        if state is None:
            fusion = self.config.fusion
            make = lambda: CellLayer(self.dim, fusion.resolution_m, fusion.chunk_cells,  # noqa: E731
                                     fusion.embedding_dtype)
            state = self.rovers[rover_id] = RoverState(rover_id, make(), make())
        return state

    def set_map_T_odom(self, rover_id: str, map_T_odom: NDArray[np.floating]) -> None:
        """Place a rover's odom frame in the map (a loop closure or relocalisation)."""
        self.rover(rover_id).map_T_odom = validate_pose(map_T_odom)

    def integrate(self, rover_id: str, stamp_s: float, depth_m: NDArray[np.float32],
                  intrinsics: Intrinsics, odom_T_camera: NDArray[np.floating],
                  tile_embeddings: NDArray[np.floating], layout: TileLayout) -> int:
        """Fuse one frame of a rover into its STM and promote what qualifies; returns points."""
        return self.integrate_projected(rover_id, project(
            self.config, stamp_s, depth_m, intrinsics, odom_T_camera, tile_embeddings, layout))

    def integrate_projected(self, rover_id: str, frame: ProjectedFrame) -> int:
        """`integrate` of a frame that `project` prepared (with this map's config)."""
        rover = self.rover(rover_id)
        result = fuse_frame(rover.stm, frame, self.config.fusion)
        self._promote(rover, result, frame.stamp_s)
        rover.frames_fused += 1
        rover.last_stamp_s = max(rover.last_stamp_s, frame.stamp_s)
        self.last_update_s = max(self.last_update_s, frame.stamp_s)
        return result.points

    def _promote(self, rover: RoverState, fused: FusionResult, stamp_s: float) -> None:
        others = [r for r in self.rovers.values() if r is not rover and len(r.stm)]
        if not others:
            promote(fused, rover.ltm, stamp_s, self.config)
            return
        # Other rovers' views of the same places count toward this rover's promotion: borrow
        # their decayed weight and viewpoint bins (rotated into this rover's odom frame).
        extra_weight, extra_mask = self._others_support(rover, others, fused.cells, stamp_s)
        promote(fused, rover.ltm, stamp_s, self.config,
                extra_weight=extra_weight, extra_viewpoints=extra_mask)

    def _others_support(self, rover: RoverState, others: list[RoverState],
                        cells: NDArray[np.int64], stamp_s: float
                        ) -> tuple[NDArray[np.float64], NDArray[np.uint8]]:
        fusion = self.config.fusion
        res = fusion.resolution_m
        weight = np.zeros(cells.shape[0])
        mask = np.zeros(cells.shape[0], np.uint8)
        centres_map = _apply(rover.map_T_odom, cell_centre(cells, res))
        for other in others:
            other_T_map = np.linalg.inv(other.map_T_odom)
            theirs = cell_of(_apply(other_T_map, centres_map), res)
            refs = other.stm.locate(theirs, create=False)
            shift = round((yaw_of(other.map_T_odom) - yaw_of(rover.map_T_odom))
                          / (2 * math.pi / fusion.viewpoint_bins))
            for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots,
                                           strict=True):
                chunk = other.stm.chunks.get(key)
                present = slots >= 0
                if chunk is None or not np.any(present):
                    continue
                idx, sl = members[present], slots[present]
                lam = rules.decay_factor(stamp_s - chunk.last_seen_s[sl], fusion.stm_half_life_s)
                weight[idx] += chunk.weight[sl] * lam
                mask[idx] |= rules.rotate_mask(chunk.viewpoints[sl], shift, fusion.viewpoint_bins)
        return weight, mask

    def placed_layers(self, memory: str) -> list[scoring.PlacedLayer]:
        if memory not in ("stm", "ltm"):
            raise ValueError(f"unknown memory {memory!r}")
        return [scoring.PlacedLayer(getattr(r, memory), r.map_T_odom, decays=(memory == "stm"))
                for r in self.rovers.values()]

    def scores(self, text_embedding: NDArray[np.floating], memory: str,
               now_s: float | None = None) -> scoring.CellScores:
        """Per map cell scores for one memory (`stm`, `ltm` or `fused`)."""
        return self.scores_many(np.asarray(text_embedding)[None, :], memory, now_s)[0]

    def scores_many(self, text_embeddings: NDArray[np.floating], memory: str,
                    now_s: float | None = None, executor: Executor | None = None,
                    candidates: int = 0) -> list[scoring.CellScores]:
        """Scores for k text embeddings (k x D) at once: one pass over the map serves them all
        (on `executor`'s threads as well, when given), and finds each one's `candidates`
        best-ranked cells (`target_candidates`) for all at once. One pass at a time: passes
        share a cache per memory."""
        if memory not in MEMORIES:
            raise ValueError(f"unknown memory {memory!r}; expected one of {MEMORIES}")
        now = self._now(now_s)
        if memory == "fused":
            stm = self.scores_many(text_embeddings, "stm", now, executor)
            ltm = self.scores_many(text_embeddings, "ltm", now, executor)
            return scoring.with_candidates(
                [scoring.fuse_memories(s, m) for s, m in zip(stm, ltm, strict=True)], candidates)
        return scoring.score_layers_many(self.placed_layers(memory), text_embeddings, now,
                                         self.config, executor, self._score_caches[memory],
                                         candidates)

    def target_candidates(self, top_k: int | None = None) -> int:
        """The best-ranked cells that `targets` looks among for `top_k` targets."""
        return scoring.candidate_count(self.config.query.top_k if top_k is None else top_k)

    def prepare_scores(self, memory: str, now_s: float | None = None) -> None:
        """Do the query-independent part of the next pass over `memory` now: a server can do
        it while a batch of queries gathers, and the pass reuses it if the map is unchanged."""
        if memory not in MEMORIES:
            raise ValueError(f"unknown memory {memory!r}; expected one of {MEMORIES}")
        now = self._now(now_s)
        for part in ("stm", "ltm") if memory == "fused" else (memory,):
            self._score_caches[part].prepare(self.placed_layers(part), now, self.config)

    def _now(self, now_s: float | None) -> float:
        now = self.last_update_s if now_s is None else now_s
        return 0.0 if not math.isfinite(now) else now

    def query(self, text_embedding: NDArray[np.floating], memory: str = "ltm",
              top_k: int | None = None, region_m: tuple[float, float, float, float] | None = None,
              now_s: float | None = None) -> QueryResult:
        return self.targets(self.scores(text_embedding, memory, now_s), memory, top_k, region_m)

    def targets(self, scores: scoring.CellScores, memory: str, top_k: int | None = None,
                region_m: tuple[float, float, float, float] | None = None) -> QueryResult:
        """Targets (and the scores they came from) of one query's cell scores."""
        return query_result(scores, memory, self.config, top_k, region_m)

    def cell_counts(self) -> dict[str, int]:
        """Stored cells per memory, over all rovers."""
        return {m: sum(len(getattr(r, m)) for r in self.rovers.values()) for m in ("stm", "ltm")}

    def nbytes(self) -> int:
        return sum(r.stm.nbytes() + r.ltm.nbytes() for r in self.rovers.values())


def project(config: MappingConfig, stamp_s: float, depth_m: NDArray[np.float32],
            intrinsics: Intrinsics, odom_T_camera: NDArray[np.floating],
            tile_embeddings: NDArray[np.floating], layout: TileLayout) -> ProjectedFrame:
    """A rover's frame back-projected into its odom frame, ready to fuse. It reads nothing of
    the map, so a server does it before taking its map lock."""
    if not math.isfinite(stamp_s):
        raise ValueError("frame stamp must be finite")
    return project_frame(depth_m, intrinsics, validate_pose(odom_T_camera), tile_embeddings,
                         layout, config, stamp_s)


def query_result(scores: scoring.CellScores, memory: str, config: MappingConfig,
                 top_k: int | None = None,
                 region_m: tuple[float, float, float, float] | None = None) -> QueryResult:
    """A query's answer from its cell scores: restricted to a region, then the top-k places."""
    if region_m is not None:
        scores = scoring.restrict(scores, region_m)
    k = config.query.top_k if top_k is None else top_k
    return QueryResult(memory, scores, scoring.top_targets(
        scores, k, config.query.target_separation_m, memory))


def _apply(pose: NDArray[np.float64], xy: NDArray[np.float64]) -> NDArray[np.float64]:
    return xy @ pose[:2, :2].T + pose[:2, 3]
