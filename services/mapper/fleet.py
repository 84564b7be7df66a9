"""One shared map for a fleet: per-rover submaps in each rover's odom frame, composed in `map`.

Design. Every rover's evidence is fused into layers (an STM and an LTM) kept in that rover's own
odom frame, where its poses are continuous (REP 105), and cut along its trajectory into submaps
(`submaps.py`): each submap is placed in the map frame by its own map <- odom, from
configuration or from SLAM's corrections (map <- odom from a time on, or a re-optimised
trajectory). A loop closure therefore changes 4x4 matrices, not the evidence: queries compose
the layers through the current transforms, so they reflect a correction at once, nothing is
re-encoded or re-fused, and LTM landmarks (kept in the same odom frame) move with the submap
that saw them. Where layers overlap, their accumulators add exactly in the composed view, and
promotion counts the viewpoints and weight of every other submap, of every rover, that saw a
cell.

The authors warp one grid with the latest transform; here each submap's evidence moves with
its own correction and nothing is resampled in storage until it settles, so repeated
corrections never blur the map. A rover that has no placement yet (no configuration, no
correction) keeps its evidence, unplaced: it answers no query until a correction places it.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper import pruning, rules, scoring
from crossmaps.services.mapper.cells import CellLayer, Chunk
from crossmaps.services.mapper.fusion import (
    FusionResult,
    ProjectedFrame,
    Support,
    fuse_frame,
    project_frame,
    promote,
    recent_contradictions,
)
from crossmaps.services.mapper.submaps import Piece, Track
from crossmaps.shared.config import FusionConfig, MappingConfig
from crossmaps.shared.geometry import Intrinsics, cell_centre, cell_of, validate_pose, yaw_of
from crossmaps.shared.tiles import TileLayout

logger = logging.getLogger(__name__)

MEMORIES = ("stm", "ltm", "fused")
LAYER_MEMORIES = ("stm", "ltm")
PRUNED_STALE_CHUNKS = 64
"""Most chunk bounds a question may find out of date and still take the pruned pass (it makes
them, about 10 ms each): a frame changes a few chunks; a restart, all of them."""
REGION_CACHES = 16
"""Region passes whose state a map keeps (`FleetMap.scores_many`): a screen's tiles at one
zoom, with room to pan; each holds its box's cells' state, about 60 bytes a cell."""

IDENTITY = np.eye(4)
IDENTITY.flags.writeable = False

Layers = dict[str, CellLayer]
"""A piece's layers by memory (`stm`, `ltm`)."""


class CellLayerOps:
    """How a `Track` splits, merges and measures CrossMaps' pieces (an STM and an LTM)."""

    def __init__(self, dim: int, fusion: FusionConfig) -> None:
        self.dim = dim
        self.fusion = fusion

    def new_layer(self) -> CellLayer:
        f = self.fusion
        return CellLayer(self.dim, f.resolution_m, f.chunk_cells, f.embedding_dtype)

    def new(self) -> Layers:
        return {memory: self.new_layer() for memory in LAYER_MEMORIES}

    def split(self, layers: Layers, starts_s: NDArray[np.float64]) -> list[Layers]:
        parts: list[Layers] = [self.new() for _ in starts_s]
        for memory in LAYER_MEMORIES:
            for part, layer in zip(parts, split_layer(layers[memory], starts_s, self.new_layer),
                                   strict=True):
                part[memory] = layer
        return parts

    def merge(self, into: Layers, layers: Layers, into_T_layers: NDArray[np.float64]) -> None:
        for memory in LAYER_MEMORIES:
            merge_layer(into[memory], layers[memory], into_T_layers, memory == "stm",
                        self.fusion)

    def extent_m(self, layers: Layers) -> tuple[float, float, float, float] | None:
        boxes = [box for box in (layer_extent_m(layers[m]) for m in LAYER_MEMORIES) if box]
        if not boxes:
            return None
        x0, y0, x1, y1 = zip(*boxes, strict=True)
        return (min(x0), min(y0), max(x1), max(y1))


def split_layer(layer: CellLayer, starts_s: NDArray[np.float64],
                new_layer: type[CellLayer] | object) -> list[CellLayer]:
    """A layer's cells dealt out to runs by their mean evidence time: a cell goes to the last
    run whose start is at or before its `mean_seen_s` (the first run for earlier ones). Cells
    keep their coordinates and state exactly; only the chunks they live in are new."""
    parts = [new_layer() for _ in starts_s]  # type: ignore[operator]
    for chunk in layer:
        n = chunk.size
        if n == 0:
            continue
        run = np.clip(np.searchsorted(starts_s, chunk.mean_seen_s[:n], side="right") - 1,
                      0, len(starts_s) - 1)
        arrays = chunk.arrays()
        for r in np.unique(run).tolist():
            chosen = np.flatnonzero(run == r)
            parts[r].chunks[chunk.key] = Chunk.from_arrays(
                chunk.key, chunk.chunk_cells, {k: v[chosen] for k, v in arrays.items()})
    for part in parts:
        part.mark_dirty(list(part.chunks))
    return parts


def layer_extent_m(layer: CellLayer) -> tuple[float, float, float, float] | None:
    """Bounding box of a layer's cells (their outer edges) in its frame; None when empty."""
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for chunk in layer:
        if chunk.size:
            cells = chunk.cells()
            lo = np.minimum(lo, cells.min(axis=0))
            hi = np.maximum(hi, cells.max(axis=0))
    if not np.all(np.isfinite(lo)):
        return None
    res = layer.resolution_m
    return (float(lo[0] * res), float(lo[1] * res), float((hi[0] + 1) * res),
            float((hi[1] + 1) * res))


def merge_layer(into: CellLayer, layer: CellLayer, into_T_layer: NDArray[np.float64],
                decays: bool, fusion: FusionConfig) -> None:
    """Add a layer's evidence to `into`, each cell placed by `into_T_layer` with the rounding
    queries use (`scoring.place_cells`), so that the merged layer scores as the two composed:
    accumulators add (STM ones decayed to the later of their stamps first, as a query decays
    each), masks turn with the transform and OR, counts add, passes and tops take the larger
    (a settled landmark keeps the height that lets seeing through its column judge it)."""
    data = layer.gather()
    if data["cells"].shape[0] == 0:
        return
    cells = scoring.place_cells(data["cells"], layer.resolution_m, into_T_layer)
    shift = scoring.bin_shift(into_T_layer, fusion.viewpoint_bins)
    mask = (rules.rotate_mask(data["viewpoints"], shift, fusion.viewpoint_bins) if shift
            else data["viewpoints"])
    _, first, unique_of = np.unique(scoring.pack_cells(cells), return_index=True,
                                       return_inverse=True)
    block = into.block(cells[first], float(data["last_seen_s"].min()))
    position = np.empty(len(block), np.int64)
    position[block.order] = np.arange(len(block))
    target = position[unique_of.reshape(-1)]
    old = block.state()
    has_old = old["count"] > 0
    last = np.where(has_old, old["last_seen_s"], -np.inf)
    np.maximum.at(last, target, data["last_seen_s"])

    def at_last(values: NDArray[np.floating], stamps: NDArray[np.float64],
                to_s: NDArray[np.float64], embedding: bool) -> NDArray[np.float64]:
        out = np.asarray(values, np.float64)
        if decays and (fusion.decay_embedding or not embedding):
            out = out * rules.decay_factor(to_s - stamps, fusion.stm_half_life_s)
        return out

    def summed(name: str, embedding: bool) -> NDArray[np.float64]:
        total = at_last(old[name], old["last_seen_s"], last, embedding)
        np.add.at(total, target, at_last(data[name], data["last_seen_s"], last[target],
                                         embedding))
        return total

    old_s = at_last(old["s_norm"], old["last_seen_s"], last, True)
    s_vec = old["direction"].astype(np.float64) * old_s[:, None]
    src_s = at_last(data["s_norm"], data["last_seen_s"], last[target], True)
    np.add.at(s_vec, target, data["direction"].astype(np.float64) * src_s[:, None])
    weight = summed("weight", False)
    timed = at_last(old["weight"], old["last_seen_s"], last, False) * old["mean_seen_s"]
    np.add.at(timed, target, at_last(data["weight"], data["last_seen_s"], last[target], False)
              * data["mean_seen_s"])
    count = old["count"].astype(np.int64)
    np.add.at(count, target, data["count"].astype(np.int64))
    views = old["viewpoints"].copy()
    np.bitwise_or.at(views, target, mask)
    passes = old["passes"].copy()
    np.maximum.at(passes, target, data["passes"])  # the same passes, seen twice: never more
    first_seen = np.where(has_old, old["first_seen_s"], np.inf)
    np.minimum.at(first_seen, target, data["first_seen_s"])
    top = np.where(has_old, old["top_m"], -np.inf).astype(np.float32)
    np.maximum.at(top, target, data["top_m"].astype(np.float32))
    s_norm = np.sqrt(np.einsum("ij,ij->i", s_vec, s_vec))
    direction = np.divide(s_vec, s_norm[:, None], out=np.zeros_like(s_vec),
                          where=s_norm[:, None] > 0)
    block.write({
        "direction": direction.astype(np.float32), "s_norm": s_norm, "weight": weight,
        "coherence_weight": summed("coherence_weight", True),
        "count": np.minimum(count, np.iinfo(np.uint32).max).astype(np.uint32),
        "viewpoints": views, "passes": passes, "first_seen_s": first_seen, "last_seen_s": last,
        "mean_seen_s": np.divide(timed, weight, out=last.copy(), where=weight > 0),
        "top_m": top.astype(np.float16),
    })


@dataclass
class RoverState:
    """A rover's submaps (in pieces of layers) and their places in the map frame."""

    rover_id: str
    track: Track[Layers]
    frames_fused: int = 0
    last_stamp_s: float = -math.inf
    odometer_m: float = 0.0
    """Camera travel in its odom frame over every frame fused (this process's)."""
    last_xy: tuple[float, float] | None = None
    """The camera's odom position at the last frame fused."""
    fixed_at_m: float = 0.0
    """`odometer_m` when a correction last moved the rover's placement (a drift fix)."""
    drift_per_m: float = 0.0
    """How far that fix moved the camera's map position, per metre travelled since the
    fix before it: the odometry's drift rate as SLAM last showed it (0: never shown)."""

    def pose_error_m(self) -> float:
        """The camera's map position error to expect now: the drift rate times the travel
        since the last fix (`PromotionConfig.miss_max_pose_error_m`)."""
        return self.drift_per_m * (self.odometer_m - self.fixed_at_m)

    def note_fix(self, before: NDArray[np.float64] | None, after: NDArray[np.float64]) -> None:
        """A correction from `before` to `after` (map <- odom): when it moves the camera's
        map position of a rover that has fused frames, it is a drift fix (a placement before
        the first frame is not)."""
        if before is None or self.last_xy is None:
            return
        at = np.array([*self.last_xy, 0.0, 1.0])
        moved = float(np.linalg.norm((after @ at)[:2] - (before @ at)[:2]))
        if moved < 1e-6:
            return
        self.drift_per_m = moved / max(self.odometer_m - self.fixed_at_m, 1.0)
        self.fixed_at_m = self.odometer_m

    @property
    def stm(self) -> CellLayer:
        """The newest piece's STM: where the rover's next frame fuses."""
        return self.track.live.layers["stm"]

    @stm.setter
    def stm(self, layer: CellLayer) -> None:
        self.track.live.layers["stm"] = layer

    @property
    def ltm(self) -> CellLayer:
        return self.track.live.layers["ltm"]

    @ltm.setter
    def ltm(self, layer: CellLayer) -> None:
        self.track.live.layers["ltm"] = layer

    @property
    def map_T_odom(self) -> NDArray[np.float64] | None:
        """The placement new evidence takes (None: the rover is not placed yet)."""
        return self.track.current

    @property
    def placed(self) -> bool:
        return self.track.current is not None

    def layers(self, memory: str) -> list[tuple[CellLayer, NDArray[np.float64] | None]]:
        """Every layer of one memory with its placement: the pieces', then the settled one."""
        out = [(piece.layers[memory], piece.map_T_odom) for piece in self.track.pieces]
        assert self.track.settled is not None
        out.append((self.track.settled[memory], self.track.settled_T))
        return out


@dataclass(frozen=True)
class QueryResult:
    memory: str
    scores: scoring.CellScores
    targets: list[scoring.Target]


@dataclass
class _LayerSummary:
    """What promotion needs to know of a layer before looking into it."""

    key: tuple
    chunk_box: tuple[int, int, int, int]
    newest_s: float
    heaviest: float


class FleetMap:
    """The shared semantic map of every rover, with STM and LTM per rover and submap."""

    def __init__(self, config: MappingConfig, dim: int,
                 default_map_T_odom: NDArray[np.floating] | None = IDENTITY) -> None:
        self.config = config
        self.dim = dim
        self.default_map_T_odom = (None if default_map_T_odom is None
                                   else validate_pose(default_map_T_odom).copy())
        """Where a rover never configured nor corrected is placed (None: nowhere, unplaced
        until its first correction; the mapper service's choice)."""
        self.rovers: dict[str, RoverState] = {}
        self.last_update_s: float = -math.inf
        """Latest sensor stamp fused by any rover."""
        self._score_caches = {memory: scoring.ScoringCache() for memory in ("stm", "ltm")}
        """Per memory, what the last pass left for the next (see `scoring.ScoringCache`)."""
        self._bound_indexes = {memory: pruning.BoundIndex() for memory in ("stm", "ltm")}
        """Per memory, the chunk bounds of the pruned pass (`pruned_targets`)."""
        self._region_caches: OrderedDict[tuple, scoring.ScoringCache] = OrderedDict()
        """Per memory and box of the latest region passes (XYZ tiles), what the last pass
        over it left: a tile asked again, for another question or after a frame, costs what
        changed in it (at most REGION_CACHES kept, least recently used dropped)."""
        self.layer_ops = CellLayerOps(dim, config.fusion)
        self._summaries: dict[int, _LayerSummary] = {}
        self.retired_landmarks = 0
        """Landmarks emptied in other layers by contradicting promotions (`_retire`)."""

    def rover(self, rover_id: str) -> RoverState:
        state = self.rovers.get(rover_id)
        if state is None:
            state = self.rovers[rover_id] = RoverState(rover_id, Track(
                self.layer_ops, self.config.submaps, self.default_map_T_odom))
        return state

    def set_map_T_odom(self, rover_id: str, map_T_odom: NDArray[np.floating]) -> None:
        """Place all of a rover's evidence by one map <- odom (a relocalisation, or the
        configured placement): a correction of everything, known now."""
        rover = self.rover(rover_id)
        self.correct(rover_id, map_T_odom, None, rover.last_stamp_s)

    def correct(self, rover_id: str, map_T_odom: NDArray[np.floating],
                applies_from_s: float | None = None, stamp_s: float = -math.inf) -> None:
        """A map <- odom for a rover's evidence stamped at or after `applies_from_s` (None:
        all of it), known at sensor time `stamp_s` (see `submaps.Track.correct`)."""
        rover = self.rover(rover_id)
        before = rover.track.current
        rover.track.correct(map_T_odom, applies_from_s, stamp_s)
        rover.note_fix(before, rover.track.current)

    def correct_trajectory(self, rover_id: str, stamps_s: Sequence[float],
                           map_T_odom: Sequence[NDArray[np.floating]], stamp_s: float) -> int:
        """A re-optimised trajectory of a rover: map <- odom at increasing stamps, known at
        `stamp_s`; returns the submaps re-anchored (see `submaps.Track.correct_trajectory`)."""
        rover = self.rover(rover_id)
        before = rover.track.current
        moved = rover.track.correct_trajectory(stamps_s, map_T_odom, stamp_s)
        rover.note_fix(before, rover.track.current)
        return moved

    def integrate(self, rover_id: str, stamp_s: float, depth_m: NDArray[np.float32],
                  intrinsics: Intrinsics, odom_T_camera: NDArray[np.floating],
                  tile_embeddings: NDArray[np.floating], layout: TileLayout) -> int:
        """Fuse one frame of a rover into its STM and promote what qualifies; returns points."""
        return self.integrate_projected(rover_id, project(
            self.config, stamp_s, depth_m, intrinsics, odom_T_camera, tile_embeddings, layout),
            odom_T_camera)

    def integrate_projected(self, rover_id: str, frame: ProjectedFrame,
                            odom_T_camera: NDArray[np.floating] | None = None,
                            select: Callable[[NDArray[np.float64] | None, ProjectedFrame],
                                             ProjectedFrame] | None = None) -> int:
        """`integrate` of a frame that `project` prepared (with this map's config); the
        camera pose (for submap boundaries and anchors) defaults to the frame's position.
        `select`, given the map <- odom of the piece the frame fuses into (None: unplaced),
        keeps the frame's points to fuse (a mapper shard's: those in its regions); the frame
        counts for the track (submaps, stamps) whatever it keeps."""
        rover = self.rover(rover_id)
        pose = np.eye(4)
        if odom_T_camera is not None:
            pose = np.asarray(odom_T_camera, np.float64)
        else:
            pose[:2, 3] = frame.camera_xy_m
        piece = rover.track.note_frame(frame.stamp_s, pose)
        xy = (float(pose[0, 3]), float(pose[1, 3]))
        if rover.last_xy is not None:
            rover.odometer_m += math.dist(xy, rover.last_xy)
        rover.last_xy = xy
        if select is not None:
            frame = select(piece.map_T_odom, frame)
        result = fuse_frame(piece.layers["stm"], frame, self.config.fusion)
        self._promote(piece, result, frame.stamp_s)
        if (self.config.promotion.retire_after_misses is not None
                and rover.pose_error_m() <= self.config.promotion.miss_max_pose_error_m):
            self.retired_landmarks += self._expected_misses(piece, frame,
                                                            rover.pose_error_m())
        rover.frames_fused += 1
        rover.last_stamp_s = max(rover.last_stamp_s, frame.stamp_s)
        self.last_update_s = max(self.last_update_s, frame.stamp_s)
        rover.track.settle(rover.last_stamp_s)
        return result.points

    def _promote(self, piece: Piece[Layers], fused: FusionResult, stamp_s: float) -> None:
        """Promote the qualifying cells a frame touched into the piece's LTM, and retire the
        landmarks that other layers hold there and the promoted evidence contradicts."""
        ltm = piece.layers["ltm"]
        others = self._support_layers(piece, fused.cells, stamp_s)
        if not others:
            promoted = promote(fused, ltm, stamp_s, self.config)
        else:
            # Other submaps' views of the same places (this rover's other pieces, other rovers)
            # count toward this promotion: borrow their decayed weight and viewpoint bins
            # (turned into this piece's odom frame).
            extra_mask, extra_passes, support = self._others_support(piece, others, fused,
                                                                      stamp_s)
            promoted = promote(fused, ltm, stamp_s, self.config, extra_viewpoints=extra_mask,
                               support=support, extra_passes=extra_passes)
        if promoted.direction.shape[0]:
            self.retired_landmarks += self._retire(piece, fused.cells[promoted.qualifies],
                                                   promoted.direction)
        if self.config.promotion.retire_min_confidence is not None:
            if not others:
                recent = recent_contradictions(fused, promoted, stamp_s, self.config)
            else:
                recent = recent_contradictions(fused, promoted, stamp_s, self.config,
                                               extra_viewpoints=extra_mask, support=support)
            if recent.direction.shape[0]:
                self.retired_landmarks += self._retire(piece, fused.cells[recent.qualifies],
                                                       recent.direction, include_own=True)

    def _retire(self, piece: Piece[Layers], cells: NDArray[np.int64],
                direction: NDArray[np.float32], include_own: bool = False) -> int:
        """Retire, in every placed LTM layer but the piece's own, the landmarks at `cells`
        (the piece's odom frame) whose direction contradicts the STM evidence just promoted
        there (cos < contradiction_cos): the place was seen again, confidently and from enough
        viewpoints, holding something else (the floor once an object went, another object).
        `promote` applies the same rule inside the piece's own LTM (a replacement); across
        layers the old landmark is emptied, so that the composed LTM answers what is there now
        and not the sum of then and now. `include_own`: the piece's own LTM too (recent
        evidence that was not promoted, `recent_contradictions`, replaces nothing there).
        Returns the landmarks retired."""
        own = piece.map_T_odom
        if own is None:
            return 0
        fusion, prom = self.config.fusion, self.config.promotion
        res, n = fusion.resolution_m, fusion.chunk_cells
        centres_map = _apply(own, cell_centre(cells, res))
        lo, hi = centres_map.min(axis=0), centres_map.max(axis=0)
        retired = 0
        for rover in self.rovers.values():
            for layer, pose in rover.layers("ltm"):
                if (pose is None or (layer is piece.layers["ltm"] and not include_own)
                        or not layer.chunks):
                    continue
                x0, y0, x1, y1 = self._summary(layer).chunk_box
                box = _placed_box((x0 * n, y0 * n, (x1 + 1) * n, (y1 + 1) * n), pose, res)
                if box[0] > hi[0] or box[2] < lo[0] or box[1] > hi[1] or box[3] < lo[1]:
                    continue
                theirs = cell_of(_apply(np.linalg.inv(pose), centres_map), res)
                refs = layer.locate(theirs, create=False)
                changed = []
                for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots,
                                               strict=True):
                    chunk = layer.chunks.get(key)
                    present = slots >= 0
                    if chunk is None or not np.any(present):
                        continue
                    sl = slots[present]
                    cos = np.vecdot(chunk.vectors(sl), direction[members[present]])
                    gone = sl[(chunk.s_norm[sl] > 0) & (cos < prom.contradiction_cos)]
                    if gone.size == 0:
                        continue
                    chunk.empty(gone)
                    changed.append(key)
                    retired += int(gone.size)
                if changed:
                    layer.mark_dirty(changed)
        return retired

    def _expected_misses(self, piece: Piece[Layers], frame: ProjectedFrame,
                         pose_error_m: float = 0.0) -> int:
        """Retirement by expected-but-missing observations (`PromotionConfig.
        retire_after_misses`): in every placed LTM layer, the landmarks within miss_range_m of
        the camera whose column the frame saw through (`rules.column_misses`) count a miss in
        their `passes` (an LTM cell's passes count its misses), those it saw holding something
        start again at 0, and those that reach retire_after_misses misses are retired, with
        the landmarks of the same thing beside them that no column can judge (`_retire_spill`).
        A landmark that this very frame promoted and sees through is withdrawn at once, alone:
        its place is empty now, and nothing else of it has been judged. The margins grow by
        `pose_error_m`, the error the rover's drift may have put in its pose. Returns the
        landmarks retired or withdrawn."""
        own = piece.map_T_odom
        if own is None or frame.depth_m is None or frame.intrinsics is None \
                or frame.layer_T_camera is None:
            return 0
        prom, res = self.config.promotion, self.config.fusion.resolution_m
        map_T_camera = own @ frame.layer_T_camera
        reach = prom.miss_range_m
        cx, cy = float(map_T_camera[0, 3]), float(map_T_camera[1, 3])
        retired = 0
        gone_m: list[NDArray[np.float64]] = []
        gone_vectors: list[NDArray[np.float32]] = []
        for rover in self.rovers.values():
            for layer, pose in rover.layers("ltm"):
                if pose is None or not layer.chunks:
                    continue
                n = layer.chunk_cells
                x0, y0, x1, y1 = self._summary(layer).chunk_box
                box = _placed_box((x0 * n, y0 * n, (x1 + 1) * n, (y1 + 1) * n), pose, res)
                if (box[0] > cx + reach or box[2] < cx - reach or box[1] > cy + reach
                        or box[3] < cy - reach):
                    continue
                layer_T_camera = np.linalg.inv(pose) @ map_T_camera
                camera_T_layer = np.linalg.inv(layer_T_camera)
                near = layer_T_camera[:2, 3] / (n * res)  # the camera, in chunks
                span = reach / (n * res)
                changed: list[tuple[int, int]] = []
                for key, chunk in layer.chunks.items():
                    if (key[0] > near[0] + span or key[0] + 1 < near[0] - span
                            or key[1] > near[1] + span or key[1] + 1 < near[1] - span
                            or chunk.size == 0):
                        continue
                    gone, vectors, withdrawn = self._judge_columns(
                        chunk, camera_T_layer, layer_T_camera, frame, changed, pose_error_m)
                    retired += withdrawn
                    if gone.size:
                        retired += int(gone.shape[0])
                        gone_m.append(_apply(pose, cell_centre(gone, res)))
                        gone_vectors.append(vectors)
                if changed:
                    layer.mark_dirty(changed)
        if gone_m:
            centres = np.concatenate(gone_m)
            spill = self._retire_spill(centres, np.concatenate(gone_vectors))
            retired += spill.shape[0]
            self._clear_stm(np.concatenate([centres, spill]))
        return retired

    def _retire_spill(self, centres_m: NDArray[np.float64],
                      vectors: NDArray[np.float32]) -> NDArray[np.float64]:
        """Retire, in every placed LTM layer, the landmarks within `miss_spill_cells` of those
        just retired by misses (at `centres_m`, map frame, with their directions `vectors`)
        that hold the same thing (cos >= contradiction_cos) and stand lower than every column
        sample, and empty the STM cells that do: the cells at the foot of an object, which
        took its label from the image tiles they shared with it, hold only floor points, and
        no column test can judge them. Returns the centres of the landmarks retired."""
        prom = self.config.promotion
        lowest = min(prom.miss_heights_m)
        r = prom.miss_spill_cells
        offsets = np.array([(dx, dy) for dy in range(-r, r + 1) for dx in range(-r, r + 1)],
                           np.int64)
        out: list[NDArray[np.float64]] = [np.zeros((0, 2))]
        for rover in self.rovers.values():
            for memory in LAYER_MEMORIES:
                for layer, pose in rover.layers(memory):
                    if pose is None or not layer.chunks:
                        continue
                    spill = self._spill_in(layer, pose, centres_m, vectors, offsets, lowest)
                    if memory == "ltm":
                        out.append(spill)
        return np.concatenate(out)

    def _spill_in(self, layer: CellLayer, pose: NDArray[np.float64],
                  centres_m: NDArray[np.float64], vectors: NDArray[np.float32],
                  offsets: NDArray[np.int64], lowest_m: float) -> NDArray[np.float64]:
        """One layer's part of `_retire_spill`: empties its low cells of the same thing near
        `centres_m` and returns their centres (map frame)."""
        prom, res = self.config.promotion, self.config.fusion.resolution_m
        theirs = cell_of(_apply(np.linalg.inv(pose), centres_m), res)
        beside = (theirs[:, None, :] + offsets[None]).reshape(-1, 2)
        owner = np.repeat(np.arange(theirs.shape[0]), offsets.shape[0])
        refs = layer.locate(beside, create=False)
        out: list[NDArray[np.float64]] = [np.zeros((0, 2))]
        changed = []
        for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots, strict=True):
            chunk = layer.chunks.get(key)
            present = slots >= 0
            if chunk is None or not np.any(present):
                continue
            sl = slots[present]
            cos = np.vecdot(chunk.vectors(sl), vectors[owner[members[present]]])
            gone = np.unique(sl[(chunk.s_norm[sl] > 0) & (chunk.top_m[sl] < lowest_m)
                                & (cos >= prom.contradiction_cos)])
            if gone.size == 0:
                continue
            out.append(_apply(pose, cell_centre(chunk.cells()[gone], res)))
            chunk.passes[gone] = 0
            chunk.empty(gone)
            changed.append(key)
        if changed:
            layer.mark_dirty(changed)
        return np.concatenate(out)

    def _clear_stm(self, centres_m: NDArray[np.float64]) -> None:
        """Empty every placed STM layer's cells under map-frame points: the evidence of what a
        landmark retired by misses was (the place was seen through again and again), so that
        it is not promoted back from the STM before it decays."""
        res = self.config.fusion.resolution_m
        for rover in self.rovers.values():
            for layer, pose in rover.layers("stm"):
                if pose is None or not layer.chunks:
                    continue
                theirs = np.unique(cell_of(_apply(np.linalg.inv(pose), centres_m), res), axis=0)
                refs = layer.locate(theirs, create=False)
                changed = []
                for key, slots in zip(refs.chunk_keys, refs.slots, strict=True):
                    chunk = layer.chunks.get(key)
                    sl = slots[slots >= 0] if chunk is not None else slots[:0]
                    if chunk is None or sl.size == 0:
                        continue
                    chunk.passes[sl] = 0
                    chunk.empty(sl)
                    changed.append(key)
                if changed:
                    layer.mark_dirty(changed)

    def _judge_columns(self, chunk: Chunk, camera_T_layer: NDArray[np.float64],
                       layer_T_camera: NDArray[np.float64], frame: ProjectedFrame,
                       changed: list[tuple[int, int]], pose_error_m: float = 0.0
                       ) -> tuple[NDArray[np.int64], NDArray[np.float32], int]:
        """One chunk's part of `_expected_misses`: update its landmarks' misses, retire those
        that reach the count and withdraw those the frame promoted (one promotion's count,
        last seen at its stamp) and sees through; returns the retired cells (layer frame),
        their directions and the number withdrawn."""
        prom, res = self.config.promotion, self.config.fusion.resolution_m
        assert frame.depth_m is not None and frame.intrinsics is not None
        none = (np.zeros((0, 2), np.int64), np.zeros((0, chunk.dim), np.float32), 0)
        slots = np.flatnonzero(chunk.s_norm[:chunk.size] > 0)
        if slots.size == 0:
            return none
        centres = cell_centre(chunk.cells()[slots], res)
        d = centres - layer_T_camera[:2, 3]
        close = np.einsum("ij,ij->i", d, d) <= prom.miss_range_m ** 2
        slots, centres = slots[close], centres[close]
        if slots.size == 0:
            return none
        u, v, expected = rules.column_depths(centres, prom.miss_heights_m, camera_T_layer,
                                             frame.intrinsics)
        measured = np.where(np.isfinite(expected), frame.depth_m[v, u], np.nan)
        missing, present = rules.column_misses(expected, measured, prom, pose_error_m,
                                               chunk.top_m[slots])
        old = chunk.passes[slots].astype(np.int64)
        misses = np.where(present, 0, np.minimum(old + missing, 255))
        moved = misses != old
        if not moved.any():
            return none
        retire = misses >= prom.retire_after_misses
        born = (chunk.count[slots] == 1) & (chunk.last_seen_s[slots] == frame.stamp_s)
        withdraw = slots[missing & born & ~retire]
        gone = slots[retire]
        vectors = chunk.vectors(gone)
        chunk.passes[slots[moved]] = misses[moved]
        for emptied in (gone, withdraw):
            if emptied.size:
                chunk.passes[emptied] = 0
                chunk.empty(emptied)
        chunk.touch(slots[moved])
        changed.append(chunk.key)
        return chunk.cells()[gone], vectors, int(withdraw.size)

    def _support_layers(self, piece: Piece[Layers], cells: NDArray[np.int64], stamp_s: float
                        ) -> list[tuple[CellLayer, NDArray[np.float64]]]:
        """The placed STM layers other than `piece`'s that may hold weight at `cells` or
        within `pass_radius_cells` of them."""
        own = piece.map_T_odom
        if own is None or cells.shape[0] == 0:
            return []
        fusion = self.config.fusion
        n = fusion.chunk_cells
        r = fusion.pass_radius_cells
        lo, hi = cells.min(axis=0) - r, cells.max(axis=0) + r
        box = _placed_box((lo[0], lo[1], hi[0] + 1, hi[1] + 1), own, fusion.resolution_m)
        found = []
        seen = 0
        for rover in self.rovers.values():
            for layer, pose in rover.layers("stm"):
                if pose is None or layer is piece.layers["stm"] or not layer.chunks:
                    continue
                seen += 1
                summary = self._summary(layer)
                x0, y0, x1, y1 = summary.chunk_box
                theirs = _placed_box((x0 * n, y0 * n, (x1 + 1) * n, (y1 + 1) * n), pose,
                                     fusion.resolution_m)
                if (theirs[0] > box[2] or theirs[2] < box[0] or theirs[1] > box[3]
                        or theirs[3] < box[1]):
                    continue
                alive = summary.heaviest * rules.decay_factor(stamp_s - summary.newest_s,
                                                              fusion.stm_half_life_s)
                if alive < fusion.stm_min_weight:
                    continue
                found.append((layer, pose))
        if len(self._summaries) > 4 * seen + 64:  # layers split or settled since: forget them
            current = {layer.serial for rover in self.rovers.values()
                       for memory in LAYER_MEMORIES for layer, _ in rover.layers(memory)}
            self._summaries = {k: v for k, v in self._summaries.items() if k in current}
        return found

    def _summary(self, layer: CellLayer) -> _LayerSummary:
        key = (layer.version, len(layer.chunks))
        summary = self._summaries.get(layer.serial)
        if summary is None or summary.key != key:
            keys = np.array(list(layer.chunks), np.int64).reshape(-1, 2)
            newest = max((float(c.last_seen_s[:c.size].max()) for c in layer if c.size),
                         default=-math.inf)
            heaviest = max((float(c.weight[:c.size].max()) for c in layer if c.size),
                           default=0.0)
            summary = self._summaries[layer.serial] = _LayerSummary(
                key, (int(keys[:, 0].min()), int(keys[:, 1].min()), int(keys[:, 0].max()),
                      int(keys[:, 1].max())), newest, heaviest)
        return summary

    def _others_support(self, piece: Piece[Layers],
                        others: list[tuple[CellLayer, NDArray[np.float64]]],
                        fused: FusionResult, stamp_s: float
                        ) -> tuple[NDArray[np.uint8], NDArray[np.int64],
                                   Callable[[NDArray[np.int64]], Support]]:
        """The other layers' viewpoint bins at every cell of a frame (turned into the piece's
        odom frame), their passes that count beside the piece's, and what gives their decayed
        S, W and coherence weight at some of them. Another layer's passes count at a cell when
        they ended pass_gap_s or more before the piece's evidence there began (or began as long
        after it ended) and its embedding agrees with the piece's (cos >= pass_agreement_cos):
        earlier laps, cut off by a correction, or another rover. They are looked for within
        `pass_radius_cells` of the cell (each layer's best agreeing cell there counts, so one
        pass seen in several neighbouring cells counts once): layers placed by different
        transforms disagree by the error that their corrections leave. A neighbour counts only
        where it is placed in the cell's own map chunk: a shard holds whole chunks, so it sees
        every pass that one map counts. Bins and S, W come from the same cell only, so that
        what is composed still adds exactly."""
        fusion = self.config.fusion
        res = fusion.resolution_m
        cells = fused.cells
        n = cells.shape[0]
        own_state = fused.state
        mask = np.zeros(n, np.uint8)
        passes = np.zeros(n, np.int64)
        own = piece.map_T_odom
        assert own is not None
        centres_map = _apply(own, cell_centre(cells, res))
        offsets = rules.disc_offsets(fusion.pass_radius_cells)
        if offsets.shape[0] > 1:
            own_chunks = np.tile(scoring.place_cells(cells, res, own) // fusion.chunk_cells,
                                 (offsets.shape[0], 1))
        found: list[tuple[Chunk, NDArray[np.int64], NDArray[np.int32]]] = []
        for layer, pose in others:
            other_T_map = np.linalg.inv(pose)
            theirs = cell_of(_apply(other_T_map, centres_map), res)
            shift = round((yaw_of(pose) - yaw_of(own)) / (2 * math.pi / fusion.viewpoint_bins))
            # offset k of cell i is row k * n + i; offset 0 is (0, 0), the cell itself
            asked = (theirs[None] + offsets[:, None]).reshape(-1, 2)
            refs = layer.locate(asked, create=False)
            if offsets.shape[0] > 1:
                in_own_chunk = np.all(scoring.place_cells(asked, res, pose) // fusion.chunk_cells
                                      == own_chunks, axis=1)
            near = np.zeros((offsets.shape[0], n), np.int64)
            for key, members, slots in zip(refs.chunk_keys, refs.groups, refs.slots,
                                           strict=True):
                chunk = layer.chunks.get(key)
                present = slots >= 0
                if chunk is None or not np.any(present):
                    continue
                rows, sl = members[present], slots[present]
                offset, idx = np.divmod(rows, n)
                apart = ((chunk.last_seen_s[sl] + fusion.pass_gap_s
                          <= own_state["first_seen_s"][idx])
                         | (own_state["last_seen_s"][idx] + fusion.pass_gap_s
                            <= chunk.first_seen_s[sl]))
                if np.any(apart):
                    cos = np.vecdot(chunk.vectors(sl), own_state["direction"][idx])
                    counted = apart & (cos >= fusion.pass_agreement_cos)
                    if offsets.shape[0] > 1:
                        counted &= (offset == 0) | in_own_chunk[rows]
                    near[offset[counted], idx[counted]] = chunk.passes[sl][counted]
                same = offset == 0
                if np.any(same):
                    idx, sl = idx[same], sl[same]
                    mask[idx] |= rules.rotate_mask(chunk.viewpoints[sl], shift,
                                                   fusion.viewpoint_bins)
                    found.append((chunk, idx, sl))
            passes += near.max(axis=0)

        def support(candidates: NDArray[np.int64]) -> Support:
            at = np.full(cells.shape[0], -1, np.int64)
            at[candidates] = np.arange(candidates.size)
            weight = np.zeros(candidates.size)
            cohw = np.zeros(candidates.size)
            s_vector = np.zeros((candidates.size, self.dim))
            top_m = np.zeros(candidates.size, np.float16)
            for chunk, idx, sl in found:
                rows = at[idx]
                keep = rows >= 0
                if not np.any(keep):
                    continue
                rows, sl = rows[keep], sl[keep]
                held = chunk.s_norm[sl] > 0
                np.maximum.at(top_m, rows[held], chunk.top_m[sl][held])
                lam = rules.decay_factor(stamp_s - chunk.last_seen_s[sl], fusion.stm_half_life_s)
                lam_s = lam if fusion.decay_embedding else np.ones_like(lam)
                np.add.at(weight, rows, chunk.weight[sl] * lam)
                np.add.at(cohw, rows, chunk.coherence_weight[sl] * lam_s)
                np.add.at(s_vector, rows, chunk.vectors(sl).astype(np.float64)
                          * (chunk.s_norm[sl] * lam_s)[:, None])
            return Support(weight, cohw, s_vector, top_m)

        return mask, passes, support

    def placed_layers(self, memory: str) -> list[scoring.PlacedLayer]:
        """Every placed layer of one memory (pieces and settled layers of every rover), each
        keyed for composition by rover, piece and memory (a key a restart keeps)."""
        if memory not in LAYER_MEMORIES:
            raise ValueError(f"unknown memory {memory!r}")
        placed = []
        for rover in self.rovers.values():
            track = rover.track
            owned = [(piece.piece_id, piece.layers, piece.map_T_odom) for piece in track.pieces]
            assert track.settled is not None
            owned.append((-1, track.settled, track.settled_T))
            for piece_id, layers, pose in owned:
                layer = layers[memory]
                if pose is not None and layer.chunks:
                    layer.order_key = (rover.rover_id, piece_id, memory)
                    placed.append(scoring.PlacedLayer(layer, pose, decays=(memory == "stm")))
        return placed

    def scores(self, text_embedding: NDArray[np.floating], memory: str,
               now_s: float | None = None) -> scoring.CellScores:
        """Per map cell scores for one memory (`stm`, `ltm` or `fused`)."""
        return self.scores_many(np.asarray(text_embedding)[None, :], memory, now_s)[0]

    def scores_many(self, text_embeddings: NDArray[np.floating], memory: str,
                    now_s: float | None = None, executor: Executor | None = None,
                    candidates: int = 0,
                    region_m: tuple[float, float, float, float] | None = None
                    ) -> list[scoring.CellScores]:
        """Scores for k text embeddings (k x D) at once: one pass over the map serves them all
        (on `executor`'s threads as well, when given), and finds each one's `candidates`
        best-ranked cells (`target_candidates`) for all at once. One pass at a time: passes
        share a cache per memory. With `region_m`, one memory's pass reads only the chunks
        that meet the box, exact inside it (`scoring.score_layers_many`); the fused memory
        picks each cell's memory by rank, whose contrast is taken over the whole map, so it
        takes the full pass."""
        if memory not in MEMORIES:
            raise ValueError(f"unknown memory {memory!r}; expected one of {MEMORIES}")
        now = self._now(now_s)
        if memory == "fused":
            stm = self.scores_many(text_embeddings, "stm", now, executor)
            ltm = self.scores_many(text_embeddings, "ltm", now, executor)
            return scoring.with_candidates(
                scoring.fuse_memories_many(stm, ltm), candidates)
        placed = self.placed_layers(memory)
        if region_m is not None:
            occupied = scoring._occupied(placed)
            if (sum(len(chunks) for _, chunks in scoring.chunks_meeting(occupied, region_m))
                    == sum(len(chunks) for _, chunks in occupied)):
                region_m = None  # every chunk meets the box: the full pass, and its cache
        cache = (self._score_caches[memory] if region_m is None
                 else self._region_cache(memory, region_m))
        return scoring.score_layers_many(placed, text_embeddings, now, self.config, executor,
                                         cache, candidates, region_m)

    def _region_cache(self, memory: str,
                      region_m: tuple[float, float, float, float]) -> scoring.ScoringCache:
        key = (memory, tuple(float(v) for v in region_m))
        cache = self._region_caches.pop(key, None) or scoring.ScoringCache(
            cosines_from=self._score_caches[memory])
        self._region_caches[key] = cache
        while len(self._region_caches) > REGION_CACHES:
            self._region_caches.popitem(last=False)
        return cache

    def prunes(self, memory: str) -> bool:
        """Whether a question for targets alone of `memory` takes the pruned pass: a map of
        `QueryConfig.pruned_targets_min_cells` or more whose chunk bounds are current but for
        at most PRUNED_STALE_CHUNKS (after a restart they are made by `warm_bounds`, not by
        the first question: 64 s for 3 M cells)."""
        least = self.config.query.pruned_targets_min_cells
        if memory not in LAYER_MEMORIES or least is None:
            return False
        placed = self.placed_layers(memory)
        if sum(len(p.layer) for p in placed) < least:
            return False
        chunks = [chunk for _, layer_chunks in scoring._occupied(placed)
                  for chunk in layer_chunks]
        return len(self._bound_indexes[memory].stale(chunks)) <= PRUNED_STALE_CHUNKS

    def warm_bounds(self, budget_chunks: int) -> int:
        """Make up to `budget_chunks` chunk bounds that the pruned pass will need (the LTM's
        first), on a map big enough to prune; how many were made. A server calls it when
        idle, so that questions find them ready."""
        least = self.config.query.pruned_targets_min_cells
        made = 0
        for memory in ("ltm", "stm"):
            placed = self.placed_layers(memory)
            if least is None or sum(len(p.layer) for p in placed) < least:
                continue
            chunks = [chunk for _, layer_chunks in scoring._occupied(placed)
                      for chunk in layer_chunks]
            made += self._bound_indexes[memory].warm(chunks, budget_chunks - made)
            if made >= budget_chunks:
                break
        return made

    def pruned_targets(self, text_embedding: NDArray[np.floating], memory: str,
                       top_k: int | None = None, now_s: float | None = None,
                       stats: pruning.PruneStats | None = None) -> list[scoring.Target]:
        """The targets of `query(text_embedding, memory, top_k)`, identical, scoring only the
        groups of cells whose bounds say they may matter (`pruning.pruned_targets`); it shares
        the full pass's state cache. STM or LTM only (the fused memory takes both passes)."""
        if memory not in LAYER_MEMORIES:
            raise ValueError(f"the pruned pass answers {LAYER_MEMORIES}, not {memory!r}")
        k = self.config.query.top_k if top_k is None else top_k
        return pruning.pruned_targets(
            self.placed_layers(memory), text_embedding, self._now(now_s), self.config,
            self._score_caches[memory], self._bound_indexes[memory], k,
            self.config.query.target_separation_m, memory, stats)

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

    def directions(self, cells: NDArray[np.int64], memory: str,
                   text_embedding: NDArray[np.floating], now_s: float | None = None
                   ) -> NDArray[np.float32]:
        """(M, D) unit directions of map cells in one memory (`scoring.cell_directions`); in
        the fused memory each cell's is the STM's or the LTM's, whichever the query's cosine
        is higher with (the memory that answers it better)."""
        if memory not in MEMORIES:
            raise ValueError(f"unknown memory {memory!r}; expected one of {MEMORIES}")
        now = self._now(now_s)
        if memory != "fused":
            return scoring.cell_directions(self.placed_layers(memory), cells, now, self.config,
                                           self.dim)
        stm, ltm = (self.directions(cells, m, text_embedding, now) for m in ("stm", "ltm"))
        q = scoring.unit_query(text_embedding)
        return np.where((ltm @ q > stm @ q)[:, None], ltm, stm)

    def query(self, text_embedding: NDArray[np.floating], memory: str = "ltm",
              top_k: int | None = None, region_m: tuple[float, float, float, float] | None = None,
              now_s: float | None = None) -> QueryResult:
        return self.targets(self.scores(text_embedding, memory, now_s), memory, top_k, region_m)

    def targets(self, scores: scoring.CellScores, memory: str, top_k: int | None = None,
                region_m: tuple[float, float, float, float] | None = None) -> QueryResult:
        """Targets (and the scores they came from) of one query's cell scores."""
        return query_result(scores, memory, self.config, top_k, region_m)

    def cell_counts(self) -> dict[str, int]:
        """Stored cells per memory, over all rovers and submaps (placed or not)."""
        return {m: sum(len(layer) for r in self.rovers.values() for layer, _ in r.layers(m))
                for m in LAYER_MEMORIES}

    def nbytes(self) -> int:
        return sum(layer.nbytes() for r in self.rovers.values() for m in LAYER_MEMORIES
                   for layer, _ in r.layers(m))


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


def _placed_box(cell_box: tuple[int, int, int, int], pose: NDArray[np.float64],
                resolution_m: float) -> tuple[float, float, float, float]:
    """The map-frame box (metres) around a box of cells [x0, x1) x [y0, y1) placed by pose."""
    x0, y0, x1, y1 = (v * resolution_m for v in cell_box)
    corners = _apply(pose, np.array([[x0, y0], [x0, y1], [x1, y0], [x1, y1]], np.float64))
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
