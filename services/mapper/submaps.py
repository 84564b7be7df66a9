"""Submaps: a rover's evidence cut along its trajectory, so that corrections can bend it.

A rover's odometry is continuous but drifts; SLAM keeps correcting where its odom frame lies in
the map (map <- odom on /tf, stamped with its time) and, after a loop closure, re-optimises the
past trajectory (nav_msgs/Path of keyframes). One rigid map <- odom per rover cannot follow that:
evidence fused a minute ago, under other drift, would move with the latest correction.

So a rover's sensor time is cut into **submaps**: a new one starts every `span_s` of sensor time
or `span_m` of camera travel, and keeps its start, its anchor (the camera pose in odom at its
first frame) and its own map <- odom transform. Corrections honour their time:

- a map <- odom correction applies to the submaps that start at or after its `applies_from_s`
  (all of them for None), after a submap boundary is put at that time;
- a trajectory correction (map <- odom at a list of stamps: what a pose-graph optimiser knows
  after a loop closure) re-anchors every submap whose reference time (the middle of its span; the
  start of the newest one) lies within its stamps, interpolated on SE(3) between the nearest two;
- where several corrections cover a submap, the newest information (sensor stamp of the
  correction) wins; evidence outside every correction keeps the last transform known for its
  time (with `interpolate_corrections`, a submap between two stamped map <- odom corrections
  is placed by interpolation between them), and a rover that was never placed takes the first
  correction it gets everywhere.

Storage. Submaps that share one transform share one pair of layers: a **piece**. While no
correction tells them apart, a rover has one piece, and fusion, promotion and queries are exactly
those of one layer per rover (nothing is split, nothing re-fused). When a correction gives the
submaps of a piece different transforms, the piece is split, cell by cell, by the mean time of
each cell's evidence (`mean_seen_s`, weighted as the cell's W): a cell goes with the submap its
evidence comes from on average. So a correction moves evidence as a pose graph moves keyframes:
by where and when it was seen, never by re-encoding or re-fusing. A cell whose evidence spans
submaps moves with their mean: its evidence lies within the drift between them of where it was
seen. New evidence after a split fuses into fresh accumulators of the newest piece: evidence
placed by different corrections never shares an accumulator.

The live (newest) piece is kept whole while every correction moves no cell of it more than
`correction_tolerance_m` from where it was when the piece started (SLAM publishes map -> odom
many times a second; a split for every millimetre would cut the live accumulators to pieces):
the piece then takes the newest transform, and no evidence lies more than twice the tolerance
from where a correction for its time puts it. Closed pieces that no correction changed for
`settle_s` of sensor time are merged into the rover's settled layers, in the map frame, by the
very rounding the queries use (an exact composition; later corrections no longer move it).

`Track` is generic over what a piece holds (`LayerOps`): CrossMaps' STM and LTM layers, or a
baseline's single layer, so the baselines compose the same submaps through the same transforms.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.config import SubmapConfig
from crossmaps.shared.geometry import (
    matrix_to_quaternion,
    quaternion_to_matrix,
    slerp,
    validate_pose,
)

L = TypeVar("L")

CORRIDOR_ENTRIES = 64
"""The stamped map <- odom corrections a track keeps for interpolation (the newest): SLAM sends
map -> odom many times a second, and only the neighbours of a new one matter to it; one older
than all of them, arriving this late, brackets nothing before it."""


class LayerOps(Protocol[L]):
    """What a `Track` needs to do with the layers of a piece."""

    def new(self) -> L:
        """Empty layers."""

    def split(self, layers: L, starts_s: NDArray[np.float64]) -> list[L]:
        """The layers' cells dealt out to len(starts_s) runs: a cell goes to the last run whose
        start is at or before its mean evidence time (the first run for earlier ones)."""

    def merge(self, into: L, layers: L, into_T_layers: NDArray[np.float64]) -> None:
        """Add `layers`' evidence, placed by `into_T_layers`, to `into` (exact composition)."""

    def extent_m(self, layers: L) -> tuple[float, float, float, float] | None:
        """Bounding box (x0, y0, x1, y1) of the layers' cells in their frame; None if empty."""


@dataclass
class Submap:
    """A span of a rover's sensor time whose evidence moves as one rigid body."""

    start_s: float
    """Sensor time it starts at (-inf for a rover's first); it ends where the next starts."""
    map_T_odom: NDArray[np.float64] | None
    """Its placement in the map (None: the rover is not placed yet)."""
    placed_s: float = -math.inf
    """Sensor stamp of the correction that placed it (-inf: configuration): newer wins."""
    anchor: NDArray[np.float64] | None = None
    """odom <- camera at its first frame (None before one)."""
    first_frame_s: float | None = None
    """Stamp of its first frame (None before one)."""
    interpolated: bool = False
    """Placed between two map <- odom corrections (`Track.corridor`): the corridor may place it
    anew whatever its stamp (in memory only; a restored submap is not)."""


@dataclass
class Piece(Generic[L]):
    """Consecutive submaps of one rover that share a transform, stored as one set of layers."""

    piece_id: int
    layers: L
    submaps: list[Submap]
    origin: NDArray[np.float64] | None
    """Its transform when it started (the live piece's tolerance is measured from it)."""
    changed_s: float = -math.inf
    """Sensor time of the last correction that changed it (settling counts from it)."""

    @property
    def map_T_odom(self) -> NDArray[np.float64] | None:
        return self.submaps[0].map_T_odom

    @property
    def start_s(self) -> float:
        return self.submaps[0].start_s


@dataclass
class Track(Generic[L]):
    """A rover's submaps, grouped in pieces, with the corrections they have been given."""

    ops: LayerOps[L]
    config: SubmapConfig
    current: NDArray[np.float64] | None
    """The map <- odom that new evidence takes (None: not placed yet)."""
    current_s: float = -math.inf
    """Sensor stamp of the correction `current` came from."""
    pieces: list[Piece[L]] = field(default_factory=list)
    settled: L | None = None
    """Evidence of settled pieces, in the map frame placed by `settled_T`."""
    settled_T: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))
    travel_m: float = 0.0
    """Camera travel since the newest submap's first frame."""
    last_xy: tuple[float, float] | None = None
    last_frame_s: float = -math.inf
    corridor: list[tuple[float, float, NDArray[np.float64]]] = field(default_factory=list)
    """The stamped map <- odom corrections in force, as (applies_from_s, stamp_s, pose) in order
    of applies_from_s (one holds from its time on until a later one; a newer one from an earlier
    time on supersedes it): between two of them a submap is placed by interpolation
    (`_interpolate_corridor`). Kept in memory only: after a restart
    the first correction brackets nothing before it (the evidence keeps its transform)."""
    counts: Counter = field(default_factory=Counter)
    """What corrections did: splits, pieces kept whole, submaps re-anchored, settled, ..."""
    removed: set[int] = field(default_factory=set)
    """Ids of pieces gone since the last `take_removed` (what persistence must delete)."""
    version: int = 0
    """Bumped whenever submaps, pieces or transforms change (what persistence must write)."""
    saved_version: int = -1
    """The version persistence last copied out."""

    def __post_init__(self) -> None:
        if self.current is not None:
            self.current = validate_pose(self.current)
        self._ids = itertools.count(max((p.piece_id for p in self.pieces), default=-1) + 1)
        if self.settled is None:
            self.settled = self.ops.new()
        if not self.pieces:
            self.pieces.append(Piece(next(self._ids), self.ops.new(),
                                     [Submap(-math.inf, self.current)], self.current))

    # -- reading ------------------------------------------------------------------------

    @property
    def live(self) -> Piece[L]:
        """The newest piece: new evidence fuses into it."""
        return self.pieces[-1]

    @property
    def submaps(self) -> list[Submap]:
        return [sm for piece in self.pieces for sm in piece.submaps]

    def placed(self) -> bool:
        return self.current is not None

    def piece_for(self, stamp_s: float) -> Piece[L]:
        """The piece whose span holds `stamp_s` (the oldest one for what is older still)."""
        for piece in reversed(self.pieces):
            if piece.start_s <= stamp_s:
                return piece
        self.counts["frame_older_than_pieces"] += 1
        return self.pieces[0]

    def map_T_odom_at(self, stamp_s: float) -> NDArray[np.float64] | None:
        """The placement of what was seen at `stamp_s`: its submap's transform (the newest
        submap's for later stamps). Stamps older than every submap kept (their pieces settled)
        take the oldest kept submap's: settled evidence keeps no submaps."""
        submaps = self.submaps
        for sm in reversed(submaps):
            if sm.start_s <= stamp_s:
                return sm.map_T_odom
        return submaps[0].map_T_odom

    # -- frames -------------------------------------------------------------------------

    def note_frame(self, stamp_s: float, odom_T_camera: NDArray[np.float64]) -> Piece[L]:
        """Account for a frame about to be fused: start a new submap when the newest has
        lasted `span_s` or the camera travelled `span_m`; returns the piece to fuse into."""
        if stamp_s < self.live.submaps[-1].start_s:
            return self.piece_for(stamp_s)  # late: it joins the evidence of its time
        xy = (float(odom_T_camera[0, 3]), float(odom_T_camera[1, 3]))
        newest = self.live.submaps[-1]
        if newest.first_frame_s is None:
            newest.first_frame_s, newest.anchor = stamp_s, odom_T_camera.copy()
            self.travel_m = 0.0
            self.version += 1
        else:
            if self.last_xy is not None and stamp_s >= self.last_frame_s:
                self.travel_m += math.dist(xy, self.last_xy)
            stale = self.current is not None and (newest.map_T_odom is None or not np.array_equal(
                newest.map_T_odom, self.current))
            if (stamp_s - newest.first_frame_s >= self.config.span_s
                    or self.travel_m >= self.config.span_m or stale):
                self._start_submap(stamp_s, odom_T_camera)
                if stale:
                    self._regroup(stamp_s)
        if stamp_s >= self.last_frame_s:
            self.last_xy, self.last_frame_s = xy, stamp_s
        return self.live

    def _start_submap(self, stamp_s: float, odom_T_camera: NDArray[np.float64]) -> None:
        self.live.submaps.append(Submap(stamp_s, self.current, self.current_s,
                                        odom_T_camera.copy(), stamp_s))
        self.travel_m = 0.0
        self.version += 1

    # -- corrections --------------------------------------------------------------------

    def correct(self, map_T_odom: NDArray[np.floating], applies_from_s: float | None,
                stamp_s: float) -> None:
        """A map <- odom for the evidence stamped at or after `applies_from_s` (None: all of
        it), known at sensor time `stamp_s` (-inf: configuration)."""
        pose = validate_pose(map_T_odom).copy()
        if applies_from_s is not None:
            self._boundary(applies_from_s)
        previous = self.current
        for piece in self.pieces:
            placed = 0
            for sm in piece.submaps:
                covered = applies_from_s is None or sm.start_s >= applies_from_s
                if sm.map_T_odom is None or (covered and sm.placed_s <= stamp_s):
                    self._place(piece, sm, pose, stamp_s)
                    placed += 1
            if placed == len(piece.submaps):  # all of its evidence is where this one says
                piece.origin = pose
        if applies_from_s is None and previous is not None and self._has_settled():
            # Settled evidence lost its submaps: a correction of all of a rover's evidence
            # moves it rigidly, by the change of the rover's placement.
            self.settled_T = pose @ np.linalg.inv(previous) @ self.settled_T
            self.version += 1
        if applies_from_s is not None and self.config.interpolate_corrections:
            self.counts["interpolated"] += self._interpolate_corridor(applies_from_s, stamp_s,
                                                                      pose)
        if self.current is None or stamp_s >= self.current_s:
            self.current, self.current_s = pose, stamp_s
            self.version += 1
        self.counts["map_T_odom"] += 1
        self._regroup(stamp_s)

    def _interpolate_corridor(self, applies_from_s: float, stamp_s: float,
                              pose: NDArray[np.float64]) -> int:
        """Record a stamped map <- odom and re-anchor the submaps between it and its stamped
        neighbours: a submap whose reference time lies strictly between two corrections'
        times takes the pose interpolated on SE(3) between theirs (as tf2 looks a transform up
        between two stamped ones), known as late as the later of their stamps (newer
        information that placed it, a trajectory, wins). Drift grows along the path between
        two corrections; holding the earlier one until the later applies left a whole
        interval with its drift. Returns the submaps re-anchored."""
        if any(t <= applies_from_s and s > stamp_s for t, s, _ in self.corridor):
            return 0  # newer information from an earlier time on holds at this one
        # It holds from its time on where nothing newer does: older ones after it are gone.
        self.corridor = [c for c in self.corridor
                         if c[0] < applies_from_s or c[1] > stamp_s]
        at = int(np.searchsorted([t for t, _, _ in self.corridor], applies_from_s))
        self.corridor.insert(at, (applies_from_s, stamp_s, pose))
        if len(self.corridor) > CORRIDOR_ENTRIES:
            dropped = len(self.corridor) - CORRIDOR_ENTRIES
            self.corridor = self.corridor[dropped:]
            at -= dropped
            if at < 0:
                return 0
        pairs = [(self.corridor[k], self.corridor[k + 1]) for k in (at - 1, at)
                 if k >= 0 and k + 1 < len(self.corridor)]
        if not pairs:
            return 0
        submaps = self.submaps
        owners = [piece for piece in self.pieces for _ in piece.submaps]
        moved = 0
        for (t0, s0, p0), (t1, s1, p1) in pairs:
            known_s = max(s0, s1)
            stamps = np.array([t0, t1])
            for i, (sm, piece) in enumerate(zip(submaps, owners, strict=True)):
                reference = self._reference_s(submaps, i)
                if (reference is None or not t0 < reference < t1 or sm.map_T_odom is None
                        or (sm.placed_s > known_s and not sm.interpolated)):
                    continue
                moved += self._place(piece, sm, interpolate_pose(stamps, [p0, p1], reference),
                                     known_s, interpolated=True)
        return moved

    def correct_trajectory(self, stamps_s: Sequence[float],
                           map_T_odom: Sequence[NDArray[np.floating]], stamp_s: float) -> int:
        """map <- odom at increasing stamps (a re-optimised trajectory), known at `stamp_s`:
        every submap whose reference time lies within them is re-anchored by interpolation.
        Returns the submaps re-anchored."""
        stamps = np.asarray(stamps_s, np.float64)
        poses = [validate_pose(p).copy() for p in map_T_odom]
        if stamps.ndim != 1 or stamps.size == 0 or stamps.size != len(poses):
            raise ValueError("a trajectory needs as many poses as stamps, at least one")
        if not np.all(np.isfinite(stamps)) or np.any(np.diff(stamps) <= 0):
            raise ValueError("trajectory stamps must be finite and strictly increasing")
        self._boundary(float(stamps[-1]))
        moved = 0
        submaps = self.submaps
        owners = [piece for piece in self.pieces for _ in piece.submaps]
        for i, (sm, piece) in enumerate(zip(submaps, owners, strict=True)):
            reference = self._reference_s(submaps, i)
            inside = reference is not None and stamps[0] <= reference <= stamps[-1]
            if sm.map_T_odom is None or (inside and sm.placed_s <= stamp_s):
                at = stamps[0] if reference is None else min(max(reference, stamps[0]),
                                                              stamps[-1])
                moved += self._place(piece, sm, interpolate_pose(stamps, poses, at), stamp_s)
        if self.current is None or stamp_s >= self.current_s:
            self.current, self.current_s = poses[-1], stamp_s
            self.version += 1
        self.counts["trajectory"] += 1
        self.counts["submaps_reanchored"] += moved
        self._regroup(stamp_s)
        return moved

    def _reference_s(self, submaps: list[Submap], i: int) -> float | None:
        """The time a submap's placement is taken at: the middle of its span, the start of the
        newest (None for one that has seen no frame and has no start)."""
        sm = submaps[i]
        start = sm.start_s if math.isfinite(sm.start_s) else sm.first_frame_s
        if i + 1 == len(submaps):
            return start
        end = submaps[i + 1].start_s
        return end if start is None else 0.5 * (start + end)

    def _place(self, piece: Piece[L], sm: Submap, pose: NDArray[np.float64],
               stamp_s: float, interpolated: bool = False) -> int:
        sm.placed_s = stamp_s if sm.interpolated and interpolated else max(sm.placed_s, stamp_s)
        sm.interpolated = interpolated
        if sm.map_T_odom is not None and np.array_equal(sm.map_T_odom, pose):
            return 0
        sm.map_T_odom = pose
        piece.changed_s = max(piece.changed_s, stamp_s)
        self.version += 1
        return 1

    def _boundary(self, t_s: float) -> None:
        """A submap boundary at `t_s` (splitting the submap that spans it)."""
        for piece in self.pieces:
            for j, sm in enumerate(piece.submaps):
                following = (piece.submaps[j + 1] if j + 1 < len(piece.submaps)
                             else self._first_after(piece))
                if sm.start_s <= t_s and (following is None or t_s < following.start_s):
                    if sm.start_s == t_s:
                        return
                    piece.submaps.insert(j + 1, Submap(t_s, sm.map_T_odom, sm.placed_s,
                                                             interpolated=sm.interpolated))
                    self.version += 1
                    return

    def _first_after(self, piece: Piece[L]) -> Submap | None:
        at = self.pieces.index(piece)
        return self.pieces[at + 1].submaps[0] if at + 1 < len(self.pieces) else None

    def _regroup(self, stamp_s: float) -> None:
        """Split every piece whose submaps no longer share one transform (by the mean time of
        each cell's evidence); the live piece within tolerance is kept whole instead."""
        pieces: list[Piece[L]] = []
        for piece in self.pieces:
            transforms = [sm.map_T_odom for sm in piece.submaps]
            if all(_same(t, transforms[0]) for t in transforms):
                pieces.append(piece)
                continue
            if piece is self.live and self._within_tolerance(piece, transforms):
                for sm in piece.submaps:
                    sm.map_T_odom = transforms[-1]
                self.counts["kept_whole"] += 1
                pieces.append(piece)
                continue
            runs = [0] + [j for j in range(1, len(transforms))
                          if not _same(transforms[j], transforms[j - 1])]
            starts = np.array([-math.inf] + [piece.submaps[j].start_s for j in runs[1:]])
            parts = self.ops.split(piece.layers, starts)
            for k, (first, layers) in enumerate(zip(runs, parts, strict=True)):
                last = runs[k + 1] if k + 1 < len(runs) else len(transforms)
                pieces.append(Piece(next(self._ids), layers, piece.submaps[first:last],
                                    transforms[first], stamp_s))
            self.removed.add(piece.piece_id)
            self.counts["splits"] += 1
            self.version += 1
        self.pieces = pieces

    def _within_tolerance(self, piece: Piece[L],
                          transforms: list[NDArray[np.float64] | None]) -> bool:
        if piece.origin is None or any(t is None for t in transforms):
            return False
        extent = self.ops.extent_m(piece.layers)
        if extent is None:
            return True
        return all(displacement_m(piece.origin, t, extent) <= self.config.correction_tolerance_m
                   for t in transforms)

    # -- settling -------------------------------------------------------------------------

    def settle(self, now_s: float) -> int:
        """Merge the closed, placed pieces no correction changed for `settle_s` into the
        settled layers; returns how many."""
        keep, merged = [], 0
        for piece in self.pieces[:-1]:
            if (piece.map_T_odom is not None and math.isfinite(piece.changed_s)
                    and now_s - piece.changed_s >= self.config.settle_s):
                self.ops.merge(self.settled, piece.layers,
                               np.linalg.inv(self.settled_T) @ piece.map_T_odom)
                self.removed.add(piece.piece_id)
                merged += 1
            else:
                keep.append(piece)
        if merged:
            self.pieces = [*keep, self.live]
            self.counts["settled"] += merged
            self.version += 1
        return merged

    def _has_settled(self) -> bool:
        return self.ops.extent_m(self.settled) is not None

    def take_removed(self) -> set[int]:
        removed, self.removed = self.removed, set()
        return removed


def _same(a: NDArray[np.float64] | None, b: NDArray[np.float64] | None) -> bool:
    if a is None or b is None:
        return a is b
    return a is b or bool(np.array_equal(a, b))


def displacement_m(a: NDArray[np.float64], b: NDArray[np.float64],
                   extent: tuple[float, float, float, float]) -> float:
    """The farthest any point of the box `extent` (in the layer's frame) lands apart under
    the two placements, in the plane (the farthest is at a corner: the gap is convex)."""
    x0, y0, x1, y1 = extent
    corners = np.array([[x0, y0], [x0, y1], [x1, y0], [x1, y1]])
    gap = corners @ (a[:2, :2] - b[:2, :2]).T + (a[:2, 3] - b[:2, 3])
    return float(np.max(np.linalg.norm(gap, axis=1)))


def interpolate_pose(stamps_s: NDArray[np.float64], poses: Sequence[NDArray[np.float64]],
                     t_s: float) -> NDArray[np.float64]:
    """The pose at `t_s` on SE(3) between the nearest two stamped poses: translation linear,
    rotation spherical (slerp), each a constant-velocity motion between them. A stamp at or
    beyond either end takes that end's pose; equal neighbours give that pose exactly."""
    if t_s <= stamps_s[0]:
        return poses[0].copy()
    if t_s >= stamps_s[-1]:
        return poses[-1].copy()
    i = int(np.searchsorted(stamps_s, t_s, side="right")) - 1
    a, b = poses[i], poses[i + 1]
    if t_s == stamps_s[i] or np.array_equal(a, b):
        return a.copy()
    f = (t_s - stamps_s[i]) / (stamps_s[i + 1] - stamps_s[i])
    qa, qb = matrix_to_quaternion(a[:3, :3]), matrix_to_quaternion(b[:3, :3])
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(slerp(qa, qb, float(f)))
    out[:3, 3] = (1.0 - f) * a[:3, 3] + f * b[:3, 3]
    return out
