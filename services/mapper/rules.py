"""The CrossMaps formulas, one small vectorised function each.

These are the paper's rules (section "Approach") with the reference implementation's defaults;
`fusion.py` applies them to whole frames and `reference.py` applies them point by point.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.config import FusionConfig, PromotionConfig
from crossmaps.shared.geometry import Intrinsics

_LN2 = math.log(2.0)


def point_confidence(z_m: NDArray[np.floating], boost: NDArray[np.floating] | float,
                     fusion: FusionConfig) -> NDArray[np.float64]:
    """Geometric point confidence: max(floor, exp(-z / d0)) times the tile-scale boost."""
    distance = np.exp(np.asarray(z_m, np.float64) / -fusion.distance_decay_m)
    return np.maximum(fusion.confidence_floor, distance) * boost


def decay_factor(elapsed_s: NDArray[np.floating] | float,
                 half_life_s: float) -> NDArray[np.float64]:
    """lambda = 2 ** (-dt / half_life) for dt >= 0; an older (out-of-order) stamp decays nothing."""
    dt = np.maximum(np.asarray(elapsed_s, np.float64), 0.0)
    if math.isinf(half_life_s):
        return np.ones_like(dt)
    return np.exp(-_LN2 * dt / half_life_s)


def gate_multiplier(cos: NDArray[np.floating], fusion: FusionConfig) -> NDArray[np.float64]:
    """Soft semantic-consistency gate on a new observation against the cell embedding.

    1 when cos >= cos_min; else t = clip((cos + 1) / (cos_min + 1), 0, 1),
    g = floor + (1 - floor) t^2, times the negative factor when cos < 0.
    """
    c = np.asarray(cos, np.float64)
    # np.minimum / np.maximum: np.clip costs 3x as much on the small arrays of one frame
    t = np.minimum(np.maximum((c + 1.0) / (fusion.gate_cos_min + 1.0), 0.0), 1.0)
    g = fusion.gate_floor + (1.0 - fusion.gate_floor) * t * t
    g = np.where(c < 0.0, g * fusion.gate_negative_factor, g)
    return np.where(c >= fusion.gate_cos_min, 1.0, g)


def viewpoint_bin(cell_xy_m: NDArray[np.floating], camera_xy_m: NDArray[np.floating],
                  bins: int) -> NDArray[np.int64]:
    """Azimuth bin of the bearing from each cell centre to the camera, in [0, bins)."""
    d = np.asarray(camera_xy_m, np.float64) - np.asarray(cell_xy_m, np.float64)
    bearing = np.mod(np.arctan2(d[..., 1], d[..., 0]), 2.0 * math.pi)
    return np.minimum((bearing / (2.0 * math.pi / bins)).astype(np.int64), bins - 1)


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.uint8)


def bins_seen(mask: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Number of viewpoint bins set in each bitmask."""
    return _POPCOUNT[np.asarray(mask, np.uint8)]


def rotate_mask(mask: NDArray[np.uint8], shift: int, bins: int) -> NDArray[np.uint8]:
    """Viewpoint bitmask of the same bearings seen in a frame rotated by `shift` bins."""
    m = np.asarray(mask, np.uint16)
    shift %= bins
    full = (1 << bins) - 1
    return (((m << shift) | (m >> (bins - shift))) & full).astype(np.uint8)


def disc_offsets(radius_cells: int) -> NDArray[np.int64]:
    """(K, 2) cell offsets (dx, dy) with dx^2 + dy^2 <= radius^2, (0, 0) first."""
    r = range(-radius_cells, radius_cells + 1)
    ring = [(dx, dy) for dx in r for dy in r
            if (dx, dy) != (0, 0) and dx * dx + dy * dy <= radius_cells * radius_cells]
    return np.array([(0, 0), *ring], np.int64)


def qualifies_by_bins(bins: NDArray[np.integer], passes: NDArray[np.integer],
                      promotion: PromotionConfig) -> NDArray[np.bool_]:
    """Seen from enough viewpoint bins over enough separate passes (support spread over time,
    not a burst): bins >= min_viewpoint_bins and passes >= min_passes_by_bins."""
    return ((np.asarray(bins, np.int64) >= promotion.min_viewpoint_bins)
            & (np.asarray(passes, np.int64) >= promotion.min_passes_by_bins))


def qualifies_by_passes(bins: NDArray[np.integer], passes: NDArray[np.integer],
                        promotion: PromotionConfig) -> NDArray[np.bool_]:
    """Enough separate passes to stand in for missing viewpoint bins:
    passes >= min_passes and bins + passes - 1 >= min_viewpoint_bins."""
    p = np.asarray(passes, np.int64)
    b = np.asarray(bins, np.int64)
    return (p >= promotion.min_passes) & (b + p - 1 >= promotion.min_viewpoint_bins)


def cell_confidence(weight: NDArray[np.floating], mask: NDArray[np.uint8],
                    fusion: FusionConfig) -> NDArray[np.float64]:
    """Cell confidence in [0, 1]: saturating in W, boosted by the viewpoints seen.

    min(1, (1 - exp(-W / W_sat)) * (1 + boost * bins_seen / bins)).
    """
    w = np.maximum(np.asarray(weight, np.float64), 0.0)
    evidence = 1.0 - np.exp(-w / fusion.confidence_saturation_w)
    views = 1.0 + fusion.viewpoint_boost * bins_seen(mask) / fusion.viewpoint_bins
    return np.minimum(1.0, evidence * views)


def coherence(s_norm: NDArray[np.floating],
              coherence_weight: NDArray[np.floating]) -> NDArray[np.float64]:
    """|S| / sum of the confidences that built S: the norm of the weighted mean unit embedding."""
    s = np.asarray(s_norm, np.float64)
    w = np.asarray(coherence_weight, np.float64)
    coh = np.divide(s, w, out=np.zeros(np.broadcast_shapes(s.shape, w.shape)), where=w > 0)
    return np.minimum(np.maximum(coh, 0.0), 1.0)  # the clip only absorbs float rounding


def shaped_coherence(coh: NDArray[np.floating],
                     promotion: PromotionConfig) -> NDArray[np.float64]:
    """clip((coh - floor) / (1 - floor), 0, 1) ** power (floor 0, power 1: the raw coherence)."""
    c = np.asarray(coh, np.float64)
    floor = promotion.coherence_floor
    shaped = np.minimum(np.maximum((c - floor) / (1.0 - floor), 0.0), 1.0)
    return shaped ** promotion.coherence_power


def column_depths(centres_xy_m: NDArray[np.floating], heights_m: tuple[float, ...],
                  camera_T_layer: NDArray[np.floating], intrinsics: Intrinsics
                  ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """Where a camera sees the columns above some cells: the pixel (u, v), nearest, and the
    expected optical depth z of each cell centre at each height (n x h each). z is NaN where
    the sample lies behind the camera or outside the image (u, v are then 0)."""
    xy = np.asarray(centres_xy_m, np.float64)
    n, h = xy.shape[0], len(heights_m)
    points = np.empty((n, h, 3))
    points[:, :, :2] = xy[:, None, :]
    points[:, :, 2] = np.asarray(heights_m, np.float64)[None, :]
    pose = np.asarray(camera_T_layer, np.float64)
    cam = points @ pose[:3, :3].T + pose[:3, 3]
    z = cam[..., 2]
    ahead = z > 1e-6
    safe = np.where(ahead, z, 1.0)
    u = np.rint(intrinsics.fx * cam[..., 0] / safe + intrinsics.cx)
    v = np.rint(intrinsics.fy * cam[..., 1] / safe + intrinsics.cy)
    inside = ahead & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    return (np.where(inside, u, 0).astype(np.int64), np.where(inside, v, 0).astype(np.int64),
            np.where(inside, z, np.nan))


def column_misses(expected_z_m: NDArray[np.floating], measured_z_m: NDArray[np.floating],
                  promotion: PromotionConfig, pose_error_m: float = 0.0,
                  top_m: NDArray[np.floating] | None = None
                  ) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Per column (row) of samples: (missing, present). With the margin m = miss_margin_m +
    miss_margin_per_m * expected + pose_error_m (what drift may have put in the camera's
    pose since SLAM last fixed it), a sample whose ray went on past it (measured > expected + m)
    was seen through, one whose ray ended at it (|measured - expected| <= m) was seen holding
    something; a nearer surface (measured < expected - m), no depth or no pixel says nothing.
    missing: at least miss_min_samples samples seen, every one seen through, and one of them
    at or below the landmark's `top_m` (its evidence's height; None: any height): above a
    landmark there is free space whether it stands there or not, so a column seen through
    above it alone says nothing of it (the floor, a rug); present: some sample ended at it."""
    expected = np.asarray(expected_z_m, np.float64)
    measured = np.asarray(measured_z_m, np.float64)
    valid = np.isfinite(expected) & np.isfinite(measured)
    margin = (promotion.miss_margin_m + pose_error_m
              + promotion.miss_margin_per_m * np.where(valid, expected, 0))
    with np.errstate(invalid="ignore"):
        through = valid & (measured > expected + margin)
        ended = valid & (np.abs(measured - expected) <= margin)
    seen = np.count_nonzero(through | ended, axis=1)
    missing = (seen >= promotion.miss_min_samples) & (np.count_nonzero(ended, axis=1) == 0)
    if top_m is not None:
        heights = np.asarray(promotion.miss_heights_m, np.float64)
        below = heights[None, :] <= np.asarray(top_m, np.float64)[:, None]
        missing &= (through & below).any(axis=1)
    return missing, ended.any(axis=1)
