"""Views: standing questions the mapper answers again when the map changes, next to the data.

A view (`wire.ViewSpec`) is a question an agent keeps asking: texts about one memory, their
`top_k` targets within a region, or, for an explorer (intent ``explore``), where the map is
thin. The mapper keeps every view in a `ViewRegistry`: each lives until it is deleted or its
lease (wall time, renewed by any use) runs out, and the registry is saved to a file beside the
map so views survive a restart. When a frame changes the map inside a view's region, the view
is marked; a marked view is answered again at most once per `min_interval_s`, every due view
in one scoring pass per memory (`score_views`), and its answer is published only when it
changed (`targets_changed`): a target appeared or disappeared, moved by more than the target
separation, or its confidence crossed a multiple of `confidence_step`.

The explorer's answer (`explore_cells`, `explore_targets`) is the paper's "sensor quality" per
map cell: confidence, viewpoint coverage (bins seen), data density (observations) and age
(sensor seconds since last seen), and ranked targets with their reason: frontiers (observed
cells beside unobserved ones), clusters of low-confidence cells and of cells seen from a single
viewpoint bin.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import os
import secrets
from collections.abc import Iterable, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper import rules, scoring
from crossmaps.services.mapper.cells import pack_cells
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.shared import wire
from crossmaps.shared.config import ConfigError, MappingConfig
from crossmaps.shared.geometry import cell_centre

logger = logging.getLogger(__name__)

VIEWS_FILE_VERSION = 1


class ViewError(ValueError):
    """A view that cannot be made (`reason` is a wire reason: shape, range, fields)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class ViewsConfig:
    """When an answer counts as changed, and what an explorer's view looks for; units in
    the names."""

    confidence_step: float = 0.1
    """A target's confidence crossing a multiple of this changes the answer."""
    max_views: int = wire.MAX_VIEWS
    low_confidence: float = 0.3
    """Explorer: cells below this confidence are weak."""
    cluster_m: float = 0.5
    """Explorer: candidate cells are grouped into blocks of this side, and touching blocks
    into one cluster (a target)."""
    min_cluster_cells: int = 3
    """Explorer: smaller clusters are noise, not targets."""
    max_cluster_m: float = 2.0
    """Explorer: clusters join only within tiles of this side, so that a long frontier or a
    large weak area gives several targets, none farther than this from its cells."""

    def __post_init__(self) -> None:
        if not 0.0 < self.confidence_step <= 1.0:
            raise ConfigError("confidence_step must lie in (0, 1]")
        if not 1 <= self.max_views <= wire.MAX_VIEWS:
            raise ConfigError(f"max_views must lie in [1, {wire.MAX_VIEWS}]")
        if not 0.0 < self.low_confidence < 1.0 or self.cluster_m <= 0.0 \
                or self.min_cluster_cells < 1 or self.max_cluster_m < self.cluster_m:
            raise ConfigError("low_confidence in (0, 1), cluster_m > 0, min_cluster_cells >= 1, "
                              "max_cluster_m >= cluster_m")


# -- the answer-changed rules -------------------------------------------------------------

def _step(confidence: float, step: float) -> int:
    return math.floor(confidence / step + 1e-9)


def targets_changed(old: Sequence[wire.Target] | Sequence[wire.ExploreTarget],
                    new: Sequence[wire.Target] | Sequence[wire.ExploreTarget],
                    separation_m: float, confidence_step: float) -> bool:
    """Whether a list of targets changed: one appeared or disappeared (the counts differ, or
    a new target has no old one of its kind within `separation_m`: it moved by more than
    that), or a matched target's confidence crossed a multiple of `confidence_step`.

    Each new target, best first, is matched to the nearest unmatched old one of its kind
    (an explorer's targets also match on their reason)."""
    if len(old) != len(new):
        return True
    left = list(old)
    for target in new:
        kind = getattr(target, "reason", None)
        best, best_d = None, math.inf
        for i, candidate in enumerate(left):
            if getattr(candidate, "reason", None) != kind:
                continue
            d = math.hypot(candidate.x_m - target.x_m, candidate.y_m - target.y_m)
            if d < best_d:
                best, best_d = i, d
        if best is None or best_d > separation_m:
            return True
        matched = left.pop(best)
        if hasattr(target, "confidence") and (
                _step(matched.confidence, confidence_step)
                != _step(target.confidence, confidence_step)):
            return True
    return False


def answer_changed(old: wire.ViewAnswer | None, answers: Sequence[wire.TextAnswer],
                   explore: Sequence[wire.ExploreTarget], separation_m: float,
                   confidence_step: float) -> bool:
    """Whether a view's new answer differs from the last one published (see
    `targets_changed`); the first answer always does."""
    if old is None:
        return True
    if [a.text for a in old.answers] != [a.text for a in answers]:
        return True
    return any(targets_changed(a.targets, b.targets, separation_m, confidence_step)
               for a, b in zip(old.answers, answers, strict=True)) \
        or targets_changed(old.explore, explore, separation_m, confidence_step)


def boxes_touch(region_m: tuple[float, ...] | None,
                changed_m: tuple[float, ...] | None) -> bool:
    """Whether a change over `changed_m` (None: anywhere) may change a view over `region_m`
    (None: the whole map); closed boxes [x0, y0, x1, y1]."""
    if region_m is None or changed_m is None:
        return True
    return not (changed_m[2] < region_m[0] or changed_m[0] > region_m[2]
                or changed_m[3] < region_m[1] or changed_m[1] > region_m[3])


# -- the registry ---------------------------------------------------------------------------

@dataclass
class View:
    """A view as the mapper keeps it."""

    view_id: str
    spec: wire.ViewSpec
    embeddings: NDArray[np.float32]
    """(len(texts), dim) float32."""
    expires_wall_s: float
    seq: int = 0
    last: wire.ViewAnswer | None = None
    """The last answer published."""
    changed_wall_s: float | None = None
    """Wall time of the first change of the map not yet answered (None: nothing to do)."""
    answered_mono_s: float = -math.inf
    """Monotonic time of the last answer (published or not)."""
    answering: bool = False
    """Whether a pass is answering it (`ViewRegistry.begin` to `record`)."""
    changed_during_wall_s: float | None = None
    """Wall time of the first change of the map marked while a pass answered the view: the
    pass may not have seen it, so the view stays marked from then on when it is recorded."""

    def info(self, now_wall_s: float) -> wire.ViewInfo:
        return wire.ViewInfo(view_id=self.view_id, spec=self.spec,
                             expires_in_s=min(wire.MAX_LEASE_S,
                                              max(0.0, self.expires_wall_s - now_wall_s)),
                             seq=self.seq)


@dataclass
class ViewRegistry:
    """Every view of a mapper, their leases and what the map's changes owe them. Times are
    passed in (wall time for leases, which survive a restart; monotonic for intervals), so
    the registry is plain state that tests drive."""

    config: ViewsConfig = field(default_factory=ViewsConfig)
    views: dict[str, View] = field(default_factory=dict)

    def create(self, spec: wire.ViewSpec, embeddings: NDArray[np.floating], dim: int | None,
               now_wall_s: float, view_id: str | None = None) -> View:
        """A new view (or, for an id that exists, its replacement), to be answered at once.
        `dim` is the map's embedding width (None before the map has a model)."""
        vectors = np.asarray(embeddings, np.float32).reshape(len(spec.texts), -1) \
            if len(spec.texts) else np.zeros((0, dim or 0), np.float32)
        if len(spec.texts) and dim is not None and vectors.shape[1] != dim:
            raise ViewError("shape", f"embeddings of width {vectors.shape[1]}, the map's "
                                     f"is {dim}")
        if view_id is None:
            view_id = secrets.token_hex(8)
        if view_id not in self.views and len(self.views) >= self.config.max_views:
            raise ViewError("range", f"at most {self.config.max_views} views")
        old = self.views.get(view_id)
        view = View(view_id, spec, vectors, now_wall_s + spec.lease_s,
                    seq=old.seq if old is not None else 0, changed_wall_s=now_wall_s)
        self.views[view_id] = view
        return view

    def get(self, view_id: str, now_wall_s: float) -> View | None:
        """A view, its lease renewed (None when unknown or expired)."""
        view = self.views.get(view_id)
        if view is None or view.expires_wall_s <= now_wall_s:
            return None
        view.expires_wall_s = now_wall_s + view.spec.lease_s
        return view

    def delete(self, view_id: str) -> View | None:
        return self.views.pop(view_id, None)

    def expire(self, now_wall_s: float) -> list[str]:
        """Drop the views whose lease ran out; their ids."""
        gone = [v for v, view in self.views.items() if view.expires_wall_s <= now_wall_s]
        for view_id in gone:
            del self.views[view_id]
        return gone

    def mark_changed(self, changed_m: tuple[float, ...] | None, now_wall_s: float) -> int:
        """The map changed over `changed_m` (None: anywhere, e.g. a correction): mark the
        views it may concern; returns how many were newly marked. A view that a pass is
        answering (`begin`) is marked for after that pass: the change may have come after
        the pass read the map, and the pass's `record` must not clear it (else the last
        frame's change could go unanswered until the next one)."""
        marked = 0
        for view in self.views.values():
            if not boxes_touch(view.spec.region_m, changed_m):
                continue
            if view.answering:
                if view.changed_during_wall_s is None:
                    view.changed_during_wall_s = now_wall_s
                    marked += 1
            elif view.changed_wall_s is None:
                view.changed_wall_s = now_wall_s
                marked += 1
        return marked

    def begin(self, views: Iterable[View]) -> None:
        """A pass is about to read the map for `views`: changes marked from now on are owed
        another answer after this one (`mark_changed`, `record`). Call it before the pass
        takes the map lock, so that no change it does not see is cleared."""
        for view in views:
            view.answering = True

    def due(self, now_mono_s: float) -> list[View]:
        """Marked views whose interval since their last answer has passed."""
        return [v for v in self.views.values() if v.changed_wall_s is not None
                and now_mono_s - v.answered_mono_s >= v.spec.min_interval_s]

    def fresh(self) -> list[View]:
        """Views never answered yet (just made or restored): their first answer is owed at
        once, ahead of the others."""
        return [v for v in self.views.values()
                if v.changed_wall_s is not None and v.answered_mono_s == -math.inf]

    def oldest_change_wall_s(self) -> float | None:
        """Wall time of the oldest change not yet answered of any marked view (None: none
        is marked): how long the next pass has kept its push waiting."""
        marks = [v.changed_wall_s for v in self.views.values() if v.changed_wall_s is not None]
        return min(marks) if marks else None

    def fusion_first_s(self, frames_queued: int, now_wall_s: float, first_s: float) -> float:
        """How long a pass should still wait for `frames_queued` frames to be fused first:
        none when no frame waits or nothing is marked, else until the oldest change it would
        answer is `first_s` old (then fusion's backlog waits for the pass instead, so that
        pushes stay bounded however loaded the mapper is)."""
        oldest = self.oldest_change_wall_s()
        if frames_queued == 0 or oldest is None:
            return 0.0
        return max(0.0, oldest + first_s - now_wall_s)

    def next_due_s(self, now_mono_s: float) -> float | None:
        """Seconds until the next marked view is due (None: none is marked)."""
        waits = [v.answered_mono_s + v.spec.min_interval_s - now_mono_s
                 for v in self.views.values() if v.changed_wall_s is not None]
        return max(0.0, min(waits)) if waits else None

    def record(self, view: View, stamp_s: float | None, answers: Sequence[wire.TextAnswer],
               explore: Sequence[wire.ExploreTarget], now_mono_s: float, now_wall_s: float,
               separation_m: float) -> wire.ViewAnswer | None:
        """Note that `view` was answered; the answer to publish when it changed, else None.
        A change marked while the pass answered it keeps it marked (`mark_changed`)."""
        changed_wall_s = view.changed_wall_s if view.changed_wall_s is not None else now_wall_s
        view.changed_wall_s, view.changed_during_wall_s = view.changed_during_wall_s, None
        view.answering = False
        view.answered_mono_s = now_mono_s
        if not answer_changed(view.last, answers, explore, separation_m,
                              self.config.confidence_step):
            return None
        view.seq += 1
        view.last = wire.ViewAnswer(
            view_id=view.view_id, seq=view.seq, stamp_s=stamp_s, answers=tuple(answers),
            explore=tuple(explore), changed_wall_s=changed_wall_s, answered_wall_s=now_wall_s)
        return view.last

    # -- persistence ----------------------------------------------------------------------

    def save(self, path: Path) -> None:
        """Write every view to `path` atomically (a temporary file, fsync, rename): a crash
        leaves the old file or the new one. JSON, embeddings as base64 little-endian float32."""
        body = {"version": VIEWS_FILE_VERSION, "views": [{
            "view_id": v.view_id, "spec": v.spec.dump(), "expires_wall_s": v.expires_wall_s,
            "seq": v.seq, "dim": int(v.embeddings.shape[1]) if v.embeddings.ndim == 2 else 0,
            "embeddings": base64.b64encode(v.embeddings.astype("<f4").tobytes()).decode()}
            for v in self.views.values()]}
        temporary = path.with_name(path.name + ".tmp")
        with open(temporary, "w", encoding="utf-8") as file:
            json.dump(body, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)

    def load(self, path: Path, now_wall_s: float) -> int:
        """Views saved by `save` (those whose lease has not run out), each to be answered
        again at once; a file that is not ours is refused with a ViewError, untouched."""
        try:
            body = json.loads(path.read_text(encoding="utf-8"))
            if body.get("version") != VIEWS_FILE_VERSION:
                raise ViewError("fields", f"views file {path} has version "
                                          f"{body.get('version')!r}, not {VIEWS_FILE_VERSION}")
            for entry in body["views"]:
                spec = wire.ViewSpec.load(entry["spec"])
                vectors = np.frombuffer(base64.b64decode(entry["embeddings"]), "<f4")
                dim = int(entry["dim"])
                view = View(wire.validate_rover_id(entry["view_id"]), spec,
                            vectors.astype(np.float32).reshape(len(spec.texts), dim)
                            if spec.texts else np.zeros((0, dim), np.float32),
                            float(entry["expires_wall_s"]), seq=int(entry["seq"]),
                            changed_wall_s=now_wall_s)
                if view.expires_wall_s > now_wall_s:
                    self.views[view.view_id] = view
        except ViewError:
            raise
        except (OSError, ValueError, KeyError, TypeError, wire.WireError) as exc:
            raise ViewError("fields", f"views file {path} is not readable: {exc}") from exc
        return len(self.views)


# -- answering ------------------------------------------------------------------------------

def score_views(fleet: FleetMap, views: Sequence[View], executor: Executor | None = None,
                now_s: float | None = None) -> dict[str, list[scoring.CellScores]]:
    """Every text of every view scored with one pass per memory for all of them (the views'
    texts stacked into one batch, as concurrent queries are): per view id, its texts' cell
    scores. A question that several views ask (the same embedding of the same memory: each
    rover's planner asking for "a chair") is scored once, and those views share its
    `CellScores` object, so `view_targets` can answer them once too. The caller holds the map
    lock; `view_targets` needs none."""
    out: dict[str, list[scoring.CellScores]] = {}
    by_memory: dict[str, list[View]] = {}
    for view in views:
        if view.spec.texts:
            by_memory.setdefault(view.spec.memory, []).append(view)
        else:
            out[view.view_id] = []
    for memory, group in by_memory.items():
        embeddings = np.concatenate([v.embeddings for v in group])
        # Rows compared as bytes: the same float32 vector is the same question, bit for bit.
        unique: dict[bytes, int] = {}
        slot, firsts = [], []
        for i, row in enumerate(embeddings):
            j = unique.setdefault(row.tobytes(), len(unique))
            if j == len(firsts):
                firsts.append(i)
            slot.append(j)
        candidates = max((fleet.target_candidates(v.spec.top_k) for v in group
                          if v.spec.region_m is None), default=0)
        scores = fleet.scores_many(embeddings[firsts], memory, now_s, executor=executor,
                                   candidates=candidates)
        rows = iter(slot)
        for view in group:
            out[view.view_id] = [scores[next(rows)] for _ in view.spec.texts]
    return out


TargetsMemo = dict[tuple, object]
"""What `view_targets` keeps within one pass: the targets of a (scores, region, top_k), the
answer of a text with those targets, and the cells of a (cells array, region) inside the
region, keyed by the objects' ids (the pass's `score_views` result keeps them alive)."""


def view_targets(fleet: FleetMap, view: View, scores: Sequence[scoring.CellScores],
                 memo: TargetsMemo | None = None) -> list[wire.TextAnswer]:
    """A view's texts' targets from their cell scores (`score_views`): what
    `fleet.targets(scores, memory, top_k, region)` gives. With a `memo` shared by the views of
    one pass, views asking one question about one region with one top_k are answered once,
    and a region's cells are found once per cells array."""
    memo = {} if memo is None else memo
    answers = []
    for text, cell_scores in zip(view.spec.texts, scores, strict=True):
        key = ("targets", id(cell_scores), view.spec.region_m, view.spec.top_k)
        targets = memo.get(key)
        if targets is None:
            region_scores = cell_scores
            if view.spec.region_m is not None:
                region_scores = _restricted(cell_scores, view.spec.region_m, memo)
            result = fleet.targets(region_scores, view.spec.memory, view.spec.top_k)
            targets = memo[key] = tuple(
                wire.Target(x_m=t.x_m, y_m=t.y_m, score=t.score, confidence=t.confidence,
                            memory=t.memory, probability=t.probability)
                for t in result.targets)
        answer = memo.get(("answer", text, key))
        if answer is None:  # views asking one text the same way share one (frozen) answer
            answer = memo[("answer", text, key)] = wire.TextAnswer(
                text=text, targets=targets)  # type: ignore[arg-type]
        answers.append(answer)  # type: ignore[arg-type]
    return answers


def _restricted(scores: scoring.CellScores, region_m: tuple[float, ...],
                memo: TargetsMemo) -> scoring.CellScores:
    """`scoring.restrict(scores, region_m)`, the region's mask found once per cells array."""
    key = ("inside", id(scores.cells), region_m)
    inside = memo.get(key)
    if inside is None:
        inside = memo[key] = scoring.inside_region(scores.cells, scores.resolution_m, region_m)
    return scoring.restrict(scores, region_m, inside)  # type: ignore[arg-type]


@dataclass(frozen=True)
class ExploreCells:
    """The explorer's per map cell quality: what a view of intent ``explore`` looks at."""

    cells: NDArray[np.int64]
    """(N, 2) map cells observed."""
    confidence: NDArray[np.float32]
    """Cell confidence (`rules.cell_confidence` of the composed decayed weight and bins)."""
    coverage: NDArray[np.uint8]
    """Viewpoint bins seen (0..bins)."""
    density: NDArray[np.uint32]
    """Observations (points fused)."""
    age_s: NDArray[np.float32]
    """Sensor seconds since the cell was last seen."""
    resolution_m: float

    def __len__(self) -> int:
        return int(self.cells.shape[0])


def explore_cells(fleet: FleetMap, memory: str, now_s: float | None = None) -> ExploreCells:
    """Compose every placed layer of `memory` (``fused``: both) per map cell that holds
    evidence (emptied, retired slots left out): decayed weights
    and observations add, viewpoint bins are OR'ed (turned with their layer), last-seen is
    the newest; then confidence from weight and bins as the map defines it."""
    config = fleet.config
    res = config.fusion.resolution_m
    now = fleet.last_update_s if now_s is None else now_s
    now = 0.0 if not math.isfinite(now) else now
    cells, weight, masks, counts, seen = [], [], [], [], []
    for part in ("stm", "ltm") if memory == "fused" else (memory,):
        for placed in fleet.placed_layers(part):
            shift = scoring.bin_shift(placed.map_T_layer, config.fusion.viewpoint_bins)
            for chunk in placed.layer:
                held = chunk.s_norm[:chunk.size] > 0  # a retired slot stays, emptied
                if not held.any():
                    continue
                a = {name: values[held] for name, values in chunk.arrays().items()}
                w = a["weight"].astype(np.float64)
                if placed.decays:
                    w = w * np.exp2(-np.maximum(now - a["last_seen_s"], 0.0)
                                    / config.fusion.stm_half_life_s)
                cells.append(scoring.place_cells(chunk.cells()[held], res,
                                                 placed.map_T_layer))
                weight.append(w)
                masks.append(rules.rotate_mask(a["viewpoints"], shift,
                                               config.fusion.viewpoint_bins))
                counts.append(a["count"].astype(np.uint64))
                seen.append(a["last_seen_s"])
    if not cells:
        empty = np.zeros(0)
        return ExploreCells(np.zeros((0, 2), np.int64), empty.astype(np.float32),
                            empty.astype(np.uint8), empty.astype(np.uint32),
                            empty.astype(np.float32), res)
    all_cells = np.concatenate(cells)
    keys, first, inverse = np.unique(pack_cells(all_cells), return_index=True,
                                     return_inverse=True)
    n = keys.size
    w_sum = np.zeros(n)
    np.add.at(w_sum, inverse, np.concatenate(weight))
    mask = np.zeros(n, np.uint8)
    np.bitwise_or.at(mask, inverse, np.concatenate(masks))
    count = np.zeros(n, np.uint64)
    np.add.at(count, inverse, np.concatenate(counts))
    last = np.full(n, -np.inf)
    np.maximum.at(last, inverse, np.concatenate(seen))
    return ExploreCells(
        cells=all_cells[first],
        confidence=rules.cell_confidence(w_sum, mask, config.fusion).astype(np.float32),
        coverage=rules.bins_seen(mask).astype(np.uint8),
        density=np.minimum(count, np.iinfo(np.uint32).max).astype(np.uint32),
        age_s=np.maximum(now - last, 0.0).astype(np.float32), resolution_m=res)


def _clusters(cells: NDArray[np.int64], block: int, tile: int) -> list[NDArray[np.int64]]:
    """Indices of `cells` grouped by blocks of `block` x `block` cells, blocks that touch
    (8-neighbours) within one tile of `tile` x `tile` blocks joined: each group one place
    (a long frontier is several places, one per tile it crosses)."""
    if cells.shape[0] == 0:
        return []
    blocks = np.floor_divide(cells, block)
    keys, inverse = np.unique(pack_cells(blocks), return_inverse=True)
    block_xy = blocks[np.unique(inverse, return_index=True)[1]]
    index = {(int(x), int(y)): i for i, (x, y) in enumerate(block_xy.tolist())}
    label = np.full(keys.size, -1, np.int64)
    groups = 0
    for start in range(keys.size):
        if label[start] >= 0:
            continue
        label[start] = groups
        stack = [start]
        while stack:
            x, y = block_xy[stack.pop()]
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    other = index.get((int(x + dx), int(y + dy)))
                    if other is not None and label[other] < 0 and \
                            (x + dx) // tile == x // tile and (y + dy) // tile == y // tile:
                        label[other] = groups
                        stack.append(other)
        groups += 1
    cell_label = label[inverse]
    order = np.argsort(cell_label, kind="stable")
    bounds = np.searchsorted(cell_label[order], np.arange(groups + 1))
    return [order[bounds[g]:bounds[g + 1]] for g in range(groups)]


def _frontier(cells: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Observed cells with an unobserved 4-neighbour."""
    keys = pack_cells(cells)
    known = np.sort(keys)
    edge = np.zeros(cells.shape[0], bool)
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        neighbour = pack_cells(cells + np.array([dx, dy]))
        at = np.searchsorted(known, neighbour)
        present = (at < known.size) & (known[np.minimum(at, known.size - 1)] == neighbour)
        edge |= ~present
    return edge


def explore_targets(quality: ExploreCells, top_k: int, config: ViewsConfig,
                    region_m: tuple[float, ...] | None = None) -> list[wire.ExploreTarget]:
    """Where the map is thin, best first, each with its reason:

    - ``frontier``: observed cells beside unobserved ones (the map's edge and its holes),
      priority the cluster's cells;
    - ``low_confidence``: cells below `low_confidence`, priority the sum of their shortfall
      (`low_confidence` - confidence) per cell / `low_confidence`;
    - ``single_view``: confident enough cells seen from one viewpoint bin only, priority half
      their count (one more side is all they need).

    Candidate cells cluster by blocks of `cluster_m` (touching blocks joined within tiles of
    `max_cluster_m`); a cluster of fewer than
    `min_cluster_cells` is none; a target is the cluster's cell nearest its centroid. Within
    a region, only its cells count (the frontier is still judged against the whole map)."""
    if len(quality) == 0:
        return []
    cells, res = quality.cells, quality.resolution_m
    inside = np.ones(len(quality), bool)
    if region_m is not None:
        centre = cell_centre(cells, res)
        inside = ((centre[:, 0] >= region_m[0]) & (centre[:, 0] <= region_m[2])
                  & (centre[:, 1] >= region_m[1]) & (centre[:, 1] <= region_m[3]))
    weak = quality.confidence < config.low_confidence
    candidates = {
        "frontier": _frontier(cells) & inside,
        "low_confidence": weak & inside,
        "single_view": (quality.coverage <= 1) & ~weak & inside,
    }
    block = max(1, round(config.cluster_m / res))
    tile = max(1, round(config.max_cluster_m / (block * res)))
    found: list[wire.ExploreTarget] = []
    for reason, mask in candidates.items():
        chosen = np.flatnonzero(mask)
        for members in _clusters(cells[chosen], block, tile):
            if members.size < config.min_cluster_cells:
                continue
            index = chosen[members]
            if reason == "frontier":
                priority = float(index.size)
            elif reason == "low_confidence":
                priority = float(np.sum(config.low_confidence - quality.confidence[index])
                                 / config.low_confidence)
            else:
                priority = 0.5 * index.size
            # Nearest the centroid in exact integer arithmetic (n c - sum), ties to the
            # lowest (x, y): the same cells always give the same target.
            members_xy = cells[index]
            offset = members_xy * index.size - members_xy.sum(axis=0)
            d2 = np.sum(offset * offset, axis=1)
            pick = np.lexsort((members_xy[:, 1], members_xy[:, 0], d2))[0]
            at = cell_centre(members_xy[pick:pick + 1], res)[0]
            found.append(wire.ExploreTarget(x_m=float(at[0]), y_m=float(at[1]), reason=reason,
                                            priority=priority, cells=int(index.size)))
    found.sort(key=lambda t: (-t.priority, t.reason, t.x_m, t.y_m))
    return found[:top_k]


def explore_quality(fleet: FleetMap, views: Iterable[View],
                    now_s: float | None = None) -> dict[str, ExploreCells]:
    """The cell quality each explore view needs, per memory (once each); under the map
    lock. `explore_targets` of each needs none."""
    return {memory: explore_cells(fleet, memory, now_s)
            for memory in {v.spec.memory for v in views if v.spec.intent == "explore"}}


def separation_m(config: MappingConfig) -> float:
    """How far a target may move before the answer counts as changed: the target
    separation (targets closer than that are one place)."""
    return config.query.target_separation_m
