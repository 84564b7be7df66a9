"""Every CrossMaps formula against numbers computed by hand."""

import math

import numpy as np
import pytest

from crossmaps.services.mapper import rules
from crossmaps.shared.config import FusionConfig, PromotionConfig

# The authors' values, so the hand-computed numbers below read as in their guide.
FUSION = FusionConfig(confidence_saturation_w=5.0)
PROMOTION = PromotionConfig(coherence_floor=0.15, coherence_power=1.5)


def test_point_confidence_distance_decay_floor_and_boost():
    # exp(-2.5 / 2.5) = e^-1 = 0.367879; times a boost of 0.86
    assert rules.point_confidence(np.array([2.5]), 0.86, FUSION)[0] == pytest.approx(
        0.367879 * 0.86, rel=1e-5)
    # exp(-12 / 2.5) = 0.0082 < floor 0.02
    assert rules.point_confidence(np.array([12.0]), 1.0, FUSION)[0] == pytest.approx(0.02)


def test_decay_half_life():
    assert rules.decay_factor(120.0, 120.0) == pytest.approx(0.5)
    assert rules.decay_factor(240.0, 120.0) == pytest.approx(0.25)
    assert rules.decay_factor(0.0, 120.0) == 1.0
    assert rules.decay_factor(-5.0, 120.0) == 1.0  # an out-of-order stamp decays nothing
    assert rules.decay_factor(1e6, math.inf) == 1.0


def test_gate_multiplier_hand_values():
    cos = np.array([0.5, 0.15, 0.0, -0.2])
    g = rules.gate_multiplier(cos, FUSION)
    assert g[0] == 1.0 and g[1] == 1.0
    # cos 0: t = 1 / 1.15 = 0.869565, g = 0.05 + 0.95 * 0.756144 = 0.768337
    assert g[2] == pytest.approx(0.05 + 0.95 * (1 / 1.15) ** 2)
    assert g[2] == pytest.approx(0.768337, rel=1e-5)
    # cos -0.2: t = 0.8 / 1.15 = 0.695652, g = (0.05 + 0.95 * 0.483932) * 0.5 = 0.254868
    assert g[3] == pytest.approx(0.254868, rel=1e-5)


def test_viewpoint_bins_and_popcount():
    cells = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    cams = np.array([[1.0, 0.1], [0.0, 1.0], [-1.0, -0.1]])
    # bearings 5.7 deg -> bin 0; 90 deg -> bin 2; 185.7 deg -> bin 4
    assert rules.viewpoint_bin(cells, cams, 8).tolist() == [0, 2, 4]
    assert rules.bins_seen(np.array([0b00011011], np.uint8)).tolist() == [4]


def test_rotate_mask():
    mask = np.array([0b10000001], np.uint8)
    assert rules.rotate_mask(mask, 1, 8).tolist() == [0b00000011]
    assert rules.rotate_mask(mask, -1, 8).tolist() == [0b11000000]


def test_cell_confidence():
    # W = 5, 2 bins: (1 - e^-1) * (1 + 0.7 * 2 / 8) = 0.632121 * 1.175 = 0.742742
    conf = rules.cell_confidence(np.array([5.0]), np.array([0b11], np.uint8), FUSION)
    assert conf[0] == pytest.approx(0.742742, rel=1e-5)
    assert rules.cell_confidence(np.array([1e3]), np.array([0xFF], np.uint8), FUSION)[0] == 1.0


def test_coherence_is_norm_of_mean_unit_embedding():
    # Two orthogonal unit embeddings with equal confidence: |(e1 + e2) / 2| = 0.707107
    c = 0.4
    s = c * np.array([1.0, 0.0]) + c * np.array([0.0, 1.0])
    coh = rules.coherence(np.array([np.linalg.norm(s)]), np.array([2 * c]))
    assert coh[0] == pytest.approx(math.sqrt(0.5))
    # Opposite embeddings cancel
    assert rules.coherence(np.array([0.0]), np.array([2.0]))[0] == 0.0


def test_shaped_coherence():
    # (0.575 - 0.15) / 0.85 = 0.5; 0.5 ** 1.5 = 0.353553
    assert rules.shaped_coherence(np.array([0.575]), PROMOTION)[0] == pytest.approx(0.353553,
                                                                                    rel=1e-5)
    raw = PromotionConfig(coherence_floor=0.0, coherence_power=1.0)
    assert rules.shaped_coherence(np.array([0.42]), raw)[0] == pytest.approx(0.42)
