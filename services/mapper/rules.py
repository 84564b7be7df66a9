"""The CrossMaps formulas, one small vectorised function each.

These are the paper's rules (section "Approach") with the reference implementation's defaults;
`fusion.py` applies them to whole frames and `reference.py` applies them point by point.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.config import FusionConfig, PromotionConfig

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
