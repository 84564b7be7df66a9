"""A plain, point-by-point implementation of the fusion and promotion rules.

It exists to check the vectorised code (`fusion.py`) in differential tests: dicts of cells keyed
by (ix, iy), float64 vectors, one Python loop iteration per depth sample, no grouping tricks. It
follows the rules exactly as `fusion.py`'s docstring states them, and shares nothing with it but
the configuration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.config import MappingConfig
from crossmaps.shared.geometry import Intrinsics
from crossmaps.shared.tiles import TileLayout


@dataclass
class ReferenceCell:
    s: NDArray[np.float64]
    weight: float = 0.0
    coherence_weight: float = 0.0
    count: int = 0
    viewpoints: int = 0
    passes: int = 0
    top_m: float = 0.0
    """The highest point fused above the floor (z), kept as the fast code keeps it: float16 of
    the float32 height."""
    first_seen_s: float = 0.0
    last_seen_s: float = 0.0
    mean_seen_s: float = 0.0
    """Mean stamp of the evidence, weighted as W: each point moves it by its share of W."""


@dataclass
class ReferenceMap:
    config: MappingConfig
    dim: int
    stm: dict[tuple[int, int], ReferenceCell] = field(default_factory=dict)
    ltm: dict[tuple[int, int], ReferenceCell] = field(default_factory=dict)

    def integrate(self, depth_m: NDArray[np.float32], intrinsics: Intrinsics,
                  odom_T_camera: NDArray[np.float64], tile_embeddings: NDArray[np.floating],
                  layout: TileLayout, stamp_s: float) -> None:
        touched = self.fuse(depth_m, intrinsics, odom_T_camera, tile_embeddings, layout, stamp_s)
        self.promote(touched, stamp_s)
        if self.config.promotion.retire_after_misses is not None:
            self.judge_columns(depth_m, intrinsics, odom_T_camera, stamp_s)

    def judge_columns(self, depth_m: NDArray[np.float32], intrinsics: Intrinsics,
                      odom_T_camera: NDArray[np.float64], stamp_s: float) -> None:
        """Retirement by expected-but-missing observations, landmark by landmark and height
        by height: a landmark's `passes` counts the frames that saw through its column; one
        that this frame promoted (count 1, last seen now) and sees through is withdrawn alone."""
        prom, res = self.config.promotion, self.config.fusion.resolution_m
        camera_T_odom = np.linalg.inv(odom_T_camera)
        camera_xy = (float(odom_T_camera[0, 3]), float(odom_T_camera[1, 3]))
        retired: list[tuple[tuple[int, int], NDArray[np.float64]]] = []
        for key, landmark in self.ltm.items():
            if not np.any(landmark.s):
                continue
            x, y = (key[0] + 0.5) * res, (key[1] + 0.5) * res
            if math.hypot(x - camera_xy[0], y - camera_xy[1]) > prom.miss_range_m:
                continue
            through = ended = through_below = 0
            for h in prom.miss_heights_m:
                cx, cy, cz = camera_T_odom[:3, :3] @ np.array([x, y, h]) + camera_T_odom[:3, 3]
                if cz <= 1e-6:
                    continue
                u = round(intrinsics.fx * cx / cz + intrinsics.cx)
                v = round(intrinsics.fy * cy / cz + intrinsics.cy)
                if not (0 <= u < intrinsics.width and 0 <= v < intrinsics.height):
                    continue
                measured = float(depth_m[v, u])
                if not math.isfinite(measured):
                    continue
                margin = prom.miss_margin_m + prom.miss_margin_per_m * cz
                if measured > cz + margin:
                    through += 1
                    through_below += h <= landmark.top_m
                elif abs(measured - cz) <= margin:
                    ended += 1
            if ended:
                landmark.passes = 0
            elif through >= prom.miss_min_samples and through_below:
                landmark.passes = min(landmark.passes + 1, 255)
                if (landmark.passes < prom.retire_after_misses and landmark.count == 1
                        and landmark.last_seen_s == stamp_s):
                    _empty(landmark, self.dim)
                    continue
            if landmark.passes >= prom.retire_after_misses:
                retired.append((key, landmark.s))
                self._empty_place(key)
        # The lower landmarks and STM cells of the same thing near each one retired go with it.
        lowest, r = min(prom.miss_heights_m), prom.miss_spill_cells
        for (x, y), s in retired:
            for dx in range(-r, r + 1):
                for dy in range(-r, r + 1):
                    for memory in (self.ltm, self.stm):
                        near = memory.get((x + dx, y + dy))
                        if near is None or not np.any(near.s) or near.top_m >= lowest:
                            continue
                        cos = float(near.s @ s) / float(np.linalg.norm(near.s)
                                                        * np.linalg.norm(s))
                        if cos >= prom.contradiction_cos:
                            _empty(near, self.dim)

    def _empty_place(self, key: tuple[int, int]) -> None:
        """Retire the landmark at `key` and empty the STM cell there."""
        for cell in (self.ltm.get(key), self.stm.get(key)):
            if cell is not None:
                _empty(cell, self.dim)

    def fuse(self, depth_m: NDArray[np.float32], intrinsics: Intrinsics,
             odom_T_camera: NDArray[np.float64], tile_embeddings: NDArray[np.floating],
             layout: TileLayout, stamp_s: float) -> list[tuple[int, int]]:
        cfg = self.config
        fusion, sampling, w = cfg.fusion, cfg.depth, cfg.tiling.coarse_weight
        coarse, fine = layout.scales
        fine_offset = coarse.count
        boost = w * coarse.boost + (1 - w) * fine.boost
        before: dict[tuple[int, int], NDArray[np.float64] | None] = {}
        added: dict[tuple[int, int], NDArray[np.float64]] = {}
        highest: dict[tuple[int, int], float] = {}
        camera_xy = (float(odom_T_camera[0, 3]), float(odom_T_camera[1, 3]))
        height, width = depth_m.shape
        offset = sampling.stride_px // 2
        for v in range(offset, height, sampling.stride_px):
            for u in range(offset, width, sampling.stride_px):
                z = float(depth_m[v, u])
                if not (sampling.min_depth_m <= z <= sampling.max_depth_m):
                    continue  # also rejects NaN
                cam = np.array([(u - intrinsics.cx) * z / intrinsics.fx,
                                (v - intrinsics.cy) * z / intrinsics.fy, z])
                world = odom_T_camera[:3, :3] @ cam + odom_T_camera[:3, 3]
                key = (math.floor(world[0] / fusion.resolution_m),
                       math.floor(world[1] / fusion.resolution_m))
                ci = (v * coarse.rows // height) * coarse.cols + (u * coarse.cols // width)
                fi = fine_offset + (v * fine.rows // height) * fine.cols + (u * fine.cols // width)
                e_c = _unit(np.asarray(tile_embeddings[ci], np.float64))
                e_f = _unit(np.asarray(tile_embeddings[fi], np.float64))
                e = _unit(w * e_c + (1 - w) * e_f)
                c = max(fusion.confidence_floor, math.exp(-z / fusion.distance_decay_m)) * boost

                if key not in before:
                    cell = self.stm.get(key)
                    if cell is None:
                        cell = self.stm[key] = ReferenceCell(
                            s=np.zeros(self.dim), first_seen_s=stamp_s, last_seen_s=stamp_s,
                            mean_seen_s=stamp_s)
                        before[key] = None
                    else:
                        lam = _decay(stamp_s - cell.last_seen_s, fusion.stm_half_life_s)
                        cell.weight *= lam
                        if fusion.decay_embedding:
                            cell.s = cell.s * lam
                            cell.coherence_weight *= lam
                        norm = float(np.linalg.norm(cell.s))
                        before[key] = cell.s / norm if norm > 0 else None
                cell = self.stm[key]
                direction = before[key]
                if direction is not None:
                    cos = float(e @ direction)
                    if cos < fusion.gate_cos_min:
                        t = min(1.0, max(0.0, (cos + 1) / (fusion.gate_cos_min + 1)))
                        g = fusion.gate_floor + (1 - fusion.gate_floor) * t * t
                        if cos < 0:
                            g *= fusion.gate_negative_factor
                        c *= g
                cell.s = cell.s + c * e
                added[key] = added.get(key, np.zeros(self.dim)) + c * e
                cell.mean_seen_s = ((cell.weight * cell.mean_seen_s + c * stamp_s)
                                    / (cell.weight + c))
                cell.weight += c
                cell.coherence_weight += c
                cell.count += 1
                highest[key] = max(highest.get(key, -math.inf), float(world[2]))

        for key in before:
            cell = self.stm[key]
            if cell.weight > fusion.stm_weight_cap:
                f = fusion.stm_weight_cap / cell.weight
                cell.s, cell.weight, cell.coherence_weight = (
                    cell.s * f, cell.weight * f, cell.coherence_weight * f)
            direction = before[key]
            if direction is not None and stamp_s - cell.last_seen_s >= fusion.pass_gap_s:
                a = added[key]
                norm = float(np.linalg.norm(a))
                cos = float(a @ direction) / norm if norm > 0 else 0.0
                cell.passes = cell.passes + 1 if cos >= fusion.pass_agreement_cos else 1
            cell.passes = min(max(cell.passes, 1), 255)
            cell.top_m = max(cell.top_m, float(np.float16(np.float32(highest[key]))))
            cx = (key[0] + 0.5) * fusion.resolution_m
            cy = (key[1] + 0.5) * fusion.resolution_m
            bearing = math.atan2(camera_xy[1] - cy, camera_xy[0] - cx) % (2 * math.pi)
            b = min(int(bearing / (2 * math.pi / fusion.viewpoint_bins)), fusion.viewpoint_bins - 1)
            cell.viewpoints |= 1 << b
            cell.last_seen_s = max(cell.last_seen_s, stamp_s)
        return list(before)

    def promote(self, keys: list[tuple[int, int]], stamp_s: float) -> None:
        fusion, prom = self.config.fusion, self.config.promotion
        for key in keys:
            cell = self.stm[key]
            norm = float(np.linalg.norm(cell.s))
            if norm == 0:
                continue
            weight = cell.weight * _decay(stamp_s - cell.last_seen_s, fusion.stm_half_life_s)
            bins = bin(cell.viewpoints).count("1")
            conf = min(1.0, (1 - math.exp(-weight / fusion.confidence_saturation_w))
                       * (1 + fusion.viewpoint_boost * bins / fusion.viewpoint_bins))
            coh = min(1.0, norm / cell.coherence_weight) if cell.coherence_weight > 0 else 0.0
            coh01 = min(1.0, max(0.0, (coh - prom.coherence_floor) / (1 - prom.coherence_floor)))
            coh01 **= prom.coherence_power
            if bins >= prom.min_viewpoint_bins:
                tau_c = (prom.min_confidence if cell.passes >= prom.min_passes_by_bins
                         else math.inf)
            elif (cell.passes >= prom.min_passes
                  and bins + cell.passes - 1 >= prom.min_viewpoint_bins):
                tau_c = prom.min_confidence_by_passes
            else:
                tau_c = math.inf
            if not (conf >= tau_c and coh01 >= prom.min_coherence
                    and cell.last_seen_s - cell.first_seen_s >= prom.min_observed_span_s):
                self._retire_by_recent_evidence(key, cell, conf, coh01)
                continue
            evidence = conf * coh01 * prom.gain
            mean_vec = cell.s / cell.coherence_weight
            landmark = self.ltm.get(key)
            if landmark is None:
                landmark = self.ltm[key] = ReferenceCell(
                    s=np.zeros(self.dim), first_seen_s=stamp_s, last_seen_s=stamp_s,
                    mean_seen_s=stamp_s)
            old_norm = float(np.linalg.norm(landmark.s))
            cos = float(cell.s @ landmark.s) / (norm * old_norm) if old_norm > 0 else 1.0
            if cos < prom.contradiction_cos:
                evidence *= prom.replacement_gain
                landmark.s = np.zeros(self.dim)
                landmark.weight = landmark.coherence_weight = 0.0
                landmark.count = landmark.viewpoints = 0
                landmark.top_m = 0.0
                landmark.first_seen_s = stamp_s
            landmark.s = landmark.s + evidence * mean_vec
            landmark.mean_seen_s = ((landmark.weight * landmark.mean_seen_s + evidence * stamp_s)
                                    / (landmark.weight + evidence))
            landmark.weight += evidence
            landmark.coherence_weight += evidence
            landmark.count += 1
            landmark.viewpoints |= cell.viewpoints
            landmark.top_m = max(landmark.top_m, cell.top_m)
            if landmark.weight > prom.ltm_weight_cap:
                f = prom.ltm_weight_cap / landmark.weight
                landmark.s, landmark.weight, landmark.coherence_weight = (
                    landmark.s * f, landmark.weight * f, landmark.coherence_weight * f)
            landmark.last_seen_s = max(landmark.last_seen_s, stamp_s)

    def _retire_by_recent_evidence(self, key: tuple[int, int], cell: ReferenceCell,
                                   conf: float, coh01: float) -> None:
        """A cell that was not promoted but whose decayed STM reaches retire_min_confidence
        and min_coherence empties a landmark there that it contradicts."""
        prom = self.config.promotion
        landmark = self.ltm.get(key)
        if (prom.retire_min_confidence is None or landmark is None
                or conf < prom.retire_min_confidence or coh01 < prom.min_coherence):
            return
        norm, old_norm = float(np.linalg.norm(cell.s)), float(np.linalg.norm(landmark.s))
        if old_norm == 0 or float(cell.s @ landmark.s) / (norm * old_norm) >= \
                prom.contradiction_cos:
            return
        landmark.s = np.zeros(self.dim)
        landmark.weight = landmark.coherence_weight = 0.0
        landmark.count = landmark.viewpoints = 0
        landmark.top_m = 0.0


def _empty(cell: ReferenceCell, dim: int) -> None:
    cell.s = np.zeros(dim)
    cell.weight = cell.coherence_weight = cell.top_m = 0.0
    cell.count = cell.viewpoints = cell.passes = 0


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def _decay(dt: float, half_life_s: float) -> float:
    if dt <= 0 or math.isinf(half_life_s):
        return 1.0
    return math.exp(-math.log(2) * dt / half_life_s)
