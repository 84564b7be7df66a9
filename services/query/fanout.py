"""A question to a map split across mapper shards: asked of every shard at once, merged exactly.

Zenoh `get`s on `crossmaps/mapper/*/score` (`QueryTarget.ALL`, `ConsolidationMode.NONE`:
every shard's reply, none merged away by Zenoh), all within the one deadline of the question:

1. `background`: each shard scores its cells and sends their cosines; the background quantile
   of each memory is taken over their union (`shards.merged_background`), the one map's.
2. `answer`: each shard ranks its cells with those backgrounds and sends its best-ranked cells
   and its heatmap; the targets are the greedy, separated walk over all of them
   (`shards.merge_targets`) and the heatmap the shards' rasters stitched (`shards.stitch`).
3. `directions` (where the calibration takes the agreement): each shard sends the cell
   directions of the merged targets in its regions, so that the query service gives them the
   three-feature probability, as one mapper's targets (`QueryService.contrasted`).

The shards asked for are the live ones (`shards.Membership`, from their liveliness tokens as
this service sees them; the configured ones with `live_owners` off), and each region is
answered by its owner over them. A gone shard's regions are answered by the survivors that
took them, from what they fused since the token went: the answer names them (`gone_shards`,
`taken_regions`: the regions of the gone shards inside the box of the answering shards'
cells, grown by a region), so that a planner knows the evidence there is short. Each shard's
candidates are kept only in the regions this service's owners give it: while a returning
shard's token is held (`rejoin_hold_s`) or where two processes see a change a moment apart,
a region is never answered twice.

A shard that does not answer a phase before the deadline (a live one: its token has not gone
yet) makes the answer partial: it is named, with the regions it owns inside the box of the
shards that answered (grown by a region), and the answer is what the others hold. Nothing
waits past the deadline.
"""

from __future__ import annotations

import logging
import secrets
import time
from dataclasses import dataclass, replace

import numpy as np
import zenoh

from crossmaps.shared import wire
from crossmaps.shared.calibration import load_calibration
from crossmaps.shared.geometry import cell_of
from crossmaps.shared.shards import (
    Membership,
    Ownership,
    Region,
    ShardConfig,
    merge_targets,
    merged_background,
    regions_in_box,
    stitch,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FanOutAnswer:
    """A sharded map's answer and how complete it is."""

    reply: wire.ScoreReply
    shards_answered: tuple[str, ...]
    missing_shards: tuple[str, ...]
    """Configured shards whose part is not in the answer (no reply before the deadline)."""
    missing_regions: tuple[Region, ...]
    """The regions those shards own inside the box of the others' cells, grown by a region."""
    background_exact: bool
    """Whether the background is the one map's (see `shards.merged_background`)."""
    gone_shards: tuple[str, ...] = ()
    """Configured shards not live (their tokens gone): their regions are answered by others."""
    taken_regions: tuple[Region, ...] = ()
    """The gone shards' regions inside the box of the answering shards' cells, grown by a
    region: answered by the shard that took them, from what it fused since."""
    handover_regions: tuple[Region, ...] = ()
    """Regions whose cells a correction moved from one shard to another and whose hand-over
    is not acknowledged yet (`migration.py`): their owner answers there without them."""

    @property
    def partial(self) -> bool:
        return bool(self.missing_shards)


class ShardsUnavailableError(RuntimeError):
    """No shard answered at all."""


class ShardFanOut:
    """Ask every shard of `config` and merge (the query service's side of `sharding.py`)."""

    def __init__(self, keys: wire.Keys, config: ShardConfig, chunk_cells: int,
                 resolution_m: float, membership: Membership | None = None) -> None:
        self.keys = keys
        self.config = config
        self.resolution_m = resolution_m
        """The map's cell side (for the regions a partial answer names)."""
        self.chunk_cells = chunk_cells
        self.membership = membership
        """The live shards (None: the configured ones always)."""
        self.ownership = Ownership.from_config(config, chunk_cells)
        """The owners over every configured shard: each region's owner when all are live."""
        self._live: Ownership = self.ownership
        self.partial_answers = 0
        self.taken_answers = 0
        self.handover_answers = 0
        """Answers with regions in hand-over between shards (`FanOutAnswer.handover_regions`)."""
        self.region_mismatch = 0
        """Answers whose shards' region size was not this service's (a configuration error)."""
        self.directions_short = 0
        """Answers whose targets' directions did not all come in time (two-feature model)."""
        self.candidates_not_theirs = 0
        """Candidates a shard sent for a region this service's owners give another (a
        change seen a moment apart): left out."""

    def counters(self) -> dict[str, int]:
        """For the query service's health: partial and taken answers, candidates left out,
        and what its membership saw."""
        return {"shards.partial_answers": self.partial_answers,
                "shards.taken_answers": self.taken_answers,
                "shards.handover_answers": self.handover_answers,
                "shards.candidates_not_theirs": self.candidates_not_theirs,
                "shards.directions_short": self.directions_short,
                "shards.region_mismatch": self.region_mismatch,
                **({} if self.membership is None else {
                    k.replace("shard.", "shards."): v
                    for k, v in self.membership.counters().items()})}

    def live_ownership(self) -> Ownership:
        """The owners over the shards live now (kept while the set is unchanged)."""
        if self.membership is None:
            return self.ownership
        shards = self.membership.live()
        if set(shards) != set(self._live.shards):
            self._live = (self.ownership if shards == frozenset(self.config.shard_ids) else
                          Ownership.from_config(self.config, self.chunk_cells, live=shards))
        return self._live

    def _gather(self, session: zenoh.Session, request: wire.ShardScoreRequest,
                kind: type[wire.M], expected: set[str], deadline: float
                ) -> tuple[dict[str, wire.M], list[str]]:
        """Every shard's reply to one phase until all `expected` answered or the deadline."""
        got: dict[str, wire.M] = {}
        errors: list[str] = []
        timeout_s = max(0.01, deadline - time.monotonic())
        replies = session.get(self.keys.shard_score(wire.ANY), payload=wire.encode(request),
                              encoding=zenoh.Encoding(wire.encoding_of(type(request))),
                              target=zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                try:
                    message = wire.decode(reply.ok.payload.to_bytes(), kind)
                except wire.WireError as exc:
                    errors.append(f"bad reply ({exc})")
                    continue
                if message.request_id == request.request_id and message.shard_id in expected:
                    got[message.shard_id] = message
            else:
                errors.append(reply.err.payload.to_string()[:300])
            if expected <= got.keys() or time.monotonic() >= deadline:
                break
        return got, errors

    def ask(self, session: zenoh.Session, embedding: np.ndarray,
            request: wire.TextQueryRequest, timeout_s: float) -> FanOutAnswer:
        """The answer of every shard that replies within `timeout_s`, merged."""
        deadline = time.monotonic() + timeout_s
        vector = np.asarray(embedding, "<f4")
        base = dict(request_id=secrets.token_hex(8), text_embedding=vector.tobytes(),
                    dim=int(vector.shape[0]), memory=request.memory, top_k=request.top_k,
                    region_m=request.region_m, include_heatmap=request.include_heatmap)
        if self.membership is not None and not self.membership.live():
            raise ShardsUnavailableError("no shard is live (no liveliness token)")
        live = self.live_ownership()
        expected = set(live.shards)
        first, errors = self._gather(
            session, wire.ShardScoreRequest(phase="background", backgrounds=(), **base),
            wire.ShardBackground, expected, deadline)
        if not first:
            raise ShardsUnavailableError("no shard answered" + (
                ": " + "; ".join(errors) if errors else ""))
        replies = list(first.values())
        parts = len(replies[0].cells)
        backgrounds, exact = [], True
        for p in range(parts):
            value, part_exact = merged_background(
                [r.samples()[p] for r in replies], [r.cells[p] for r in replies],
                replies[0].quantile, replies[0].contrast_cells)
            backgrounds.append(value)
            exact &= part_exact
        second, errors = self._gather(
            session, wire.ShardScoreRequest(phase="answer", backgrounds=tuple(backgrounds),
                                            **base),
            wire.ShardCandidates, set(first), deadline)
        if errors:
            logger.warning("shard answers refused: %s", "; ".join(errors)[:500])
        reply = self._merge(request, list(second.values()), live)
        if reply.targets and load_calibration().uses_agreement:
            reply = self._with_directions(session, reply, base, set(second), deadline)
        answered = tuple(sorted(second))
        missing = tuple(sorted(expected - second.keys()))
        gone = tuple(sorted(set(self.config.shard_ids) - expected))
        box = self._box(replies)
        taken = self._regions_of(gone, box, self.ownership)
        if taken:
            self.taken_answers += 1
        handover = tuple(sorted({(int(r[0]), int(r[1])) for a in second.values()
                                 for r in a.handover_array()}))
        if handover:
            self.handover_answers += 1
        return FanOutAnswer(reply, answered, missing, self._missing_regions(missing, box, live),
                            exact, gone, taken, handover)

    def _with_directions(self, session: zenoh.Session, reply: wire.ScoreReply, base: dict,
                         asked: set[str], deadline: float) -> wire.ScoreReply:
        """The reply with its targets' cell directions (the third phase: each owner sends
        those of the targets in its regions), from which the query service gives the
        targets the calibration's agreement feature, as for one mapper. Without all of them
        before the deadline, none (the two-feature model stands, `directions_short`)."""
        cells = cell_of(np.array([[t.x_m, t.y_m] for t in reply.targets]), self.resolution_m)
        request = wire.ShardScoreRequest(
            phase="directions", backgrounds=(),
            target_cells=np.ascontiguousarray(cells, "<i8").tobytes(), **base)
        got, errors = self._gather(session, request, wire.ShardDirections, asked, deadline)
        if errors:
            logger.warning("shard directions refused: %s", "; ".join(errors)[:500])
        by_cell: dict[tuple[int, int], np.ndarray] = {}
        for message in got.values():
            if message.directions is None:
                continue
            for cell, vector in zip(message.cells_array().tolist(),
                                    message.directions.array(), strict=True):
                by_cell[(cell[0], cell[1])] = vector
        vectors = [by_cell.get((int(c[0]), int(c[1]))) for c in cells]
        if any(v is None for v in vectors):
            self.directions_short += 1
            return reply
        return replace(reply, directions=wire.TargetDirections.build(np.stack(vectors)))

    def _merge(self, request: wire.TextQueryRequest, answers: list[wire.ShardCandidates],
               live: Ownership | None = None) -> wire.ScoreReply:
        stamps = [a.map_stamp_s for a in answers if a.map_stamp_s is not None]
        if not answers or not any(a.cells_scored for a in answers):
            return wire.ScoreReply(memory=request.memory, targets=(), heatmap=None,
                                   cells_scored=0, map_stamp_s=max(stamps, default=None),
                                   found=False)
        arrays = [a.arrays() for a in answers]
        if live is not None and self._same_regions(answers):
            arrays = [self._theirs(a.shard_id, x, live) for a, x in zip(answers, arrays,
                                                                        strict=True)]
        cells = np.concatenate([x[0] for x in arrays])
        rank, heat, confidence = (np.concatenate([x[i] for x in arrays]) for i in (1, 2, 3))
        resolution = answers[0].resolution_m
        merged = merge_targets(cells, rank, heat, confidence, request.top_k,
                               answers[0].target_separation_m, resolution)
        calibration = load_calibration().without_agreement()  # until the directions come
        targets = tuple(wire.Target(x_m=t.x_m, y_m=t.y_m, score=t.score,
                                    confidence=t.confidence, memory=request.memory,
                                    probability=calibration.probability(t.score, t.confidence))
                        for t in merged)
        raster = None
        if request.include_heatmap:
            stitched = stitch([(a.heatmap.origin_m, a.heatmap.resolution_m, a.heatmap.array())
                               for a in answers if a.heatmap is not None])
            if stitched is not None:
                raster = wire.Heatmap.build(stitched[0], resolution, stitched[1])
        found = bool(targets) and calibration.found(targets[0].probability)
        return wire.ScoreReply(memory=request.memory, targets=targets, heatmap=raster,
                               cells_scored=sum(a.cells_scored for a in answers),
                               map_stamp_s=max(stamps, default=None), found=found)

    def _same_regions(self, answers: list[wire.ShardCandidates]) -> bool:
        """Whether the shards' regions are this service's (else its owners are not theirs:
        candidates are not judged by them, and the answer's regions are counted wrong:
        `shards.region_mismatch`; `crossmaps query --shards-config` gives the shards' file)."""
        theirs = {a.region_cells for a in answers if a.region_cells is not None}
        if theirs <= {self.ownership.region_cells}:
            return True
        if not self.region_mismatch:
            logger.error("the shards' regions are %s cells, this service's %d: pass the "
                         "shards' settings file (--shards-config)", sorted(theirs),
                         self.ownership.region_cells)
        self.region_mismatch += 1
        return False

    def _theirs(self, shard_id: str, arrays: tuple[np.ndarray, ...], live: Ownership
                ) -> tuple[np.ndarray, ...]:
        """A shard's candidates in the regions the live owners give it (all, unless this
        service and that shard saw a membership change a moment apart)."""
        if arrays[0].shape[0] == 0:
            return arrays
        keep = live.mask(arrays[0], shard_id)
        if bool(keep.all()):
            return arrays
        self.candidates_not_theirs += int(keep.size - keep.sum())
        return tuple(x[keep] for x in arrays)

    def _box(self, seen: list[wire.ShardBackground]
             ) -> tuple[float, float, float, float] | None:
        """The box of the answering shards' cells, grown by a region (None: no cells)."""
        boxes = [r.extent_m for r in seen if r.extent_m is not None]
        if not boxes:
            return None
        side = self.ownership.region_cells * self.resolution_m
        return (min(b[0] for b in boxes) - side, min(b[1] for b in boxes) - side,
                max(b[2] for b in boxes) + side, max(b[3] for b in boxes) + side)

    def _regions_of(self, shards: tuple[str, ...], box: tuple[float, float, float, float] | None,
                    ownership: Ownership) -> tuple[Region, ...]:
        """The regions of `box` that `ownership` gives to one of `shards`."""
        if not shards or box is None:
            return ()
        side = self.ownership.region_cells * self.resolution_m
        return tuple(r for r in regions_in_box(box, side) if ownership.owner(r) in shards)

    def _missing_regions(self, missing: tuple[str, ...],
                         box: tuple[float, float, float, float] | None,
                         live: Ownership) -> tuple[Region, ...]:
        if not missing:
            return ()
        self.partial_answers += 1
        return self._regions_of(missing, box, live)
