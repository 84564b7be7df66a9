"""Every CrossMaps formula against numbers computed by hand."""

import math

import numpy as np
import pytest

from crossmaps.services.mapper import rules
from crossmaps.shared.config import FusionConfig, PromotionConfig
from crossmaps.shared.geometry import Intrinsics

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


def test_column_depths_projects_a_cell_column_by_hand():
    # A camera at the origin looking along +x (optical z = +x, x = -y, y = -z), 1 m up.
    intrinsics = Intrinsics(fx=100.0, fy=100.0, cx=50.0, cy=40.0, width=100, height=80)
    layer_T_camera = np.eye(4)
    layer_T_camera[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    layer_T_camera[2, 3] = 1.0
    camera_T_layer = np.linalg.inv(layer_T_camera)
    # (2, 0.5) at 0.5 m: optical (x, y, z) = (-0.5, 0.5, 2): u = 100 * -0.25 + 50 = 25,
    # v = 100 * 0.25 + 40 = 65; at 1.5 m: y = -0.5, v = 15. Behind the camera: NaN.
    u, v, z = rules.column_depths(np.array([[2.0, 0.5], [-1.0, 0.0]]), (0.5, 1.5),
                                  camera_T_layer, intrinsics)
    assert u[0].tolist() == [25, 25] and v[0].tolist() == [65, 15]
    np.testing.assert_allclose(z[0], [2.0, 2.0])
    assert np.isnan(z[1]).all() and u[1].tolist() == [0, 0]
    # Outside the image: (2, -2) at 1 m has u = 100 * 1 + 50 = 150 >= 100.
    assert np.isnan(rules.column_depths(np.array([[2.0, -2.0]]), (1.0,), camera_T_layer,
                                        intrinsics)[2]).all()


def test_column_misses_by_hand():
    prom = PromotionConfig(miss_margin_m=0.2, miss_margin_per_m=0.1, miss_min_samples=2)
    nan = np.nan
    # expected 2 m: margin 0.2 + 0.1 * 2 = 0.4. Seen through: measured > 2.4; ended: 1.6-2.4.
    expected = np.array([[2.0, 2.0, 2.0],    # two through, one nearer surface: missing
                         [2.0, 2.0, 2.0],    # one through, one ended: present
                         [2.0, 2.0, nan],    # one through, one without depth: too few seen
                         [2.0, 2.0, 2.0]])   # all hidden behind something nearer: nothing
    measured = np.array([[2.5, 3.0, 1.0],
                         [2.5, 2.3, 1.0],
                         [2.5, nan, 9.0],
                         [1.0, 1.5, 0.5]])
    missing, present = rules.column_misses(expected, measured, prom)
    assert missing.tolist() == [True, False, False, False]
    assert present.tolist() == [False, True, False, False]
    # A pose that may be 0.2 m off: margin 0.6, ended is 1.4-2.6 and through > 2.6: 2.5 and
    # 1.5 now end at their columns, so every row holds something and none is missing.
    missing, present = rules.column_misses(expected, measured, prom, pose_error_m=0.2)
    assert missing.tolist() == [False, False, False, False]
    assert present.tolist() == [True, True, True, True]


def test_column_misses_need_a_sample_seen_through_below_the_landmarks_top():
    # Samples at 0.25, 0.5 and 1.0 m, expected 2 m away: margin 0.2 + 0.1 * 2 = 0.4, seen
    # through past 2.4 m, ended within 1.6-2.4 m; two samples seen make a judgement.
    prom = PromotionConfig(miss_heights_m=(0.25, 0.5, 1.0), miss_margin_m=0.2,
                           miss_margin_per_m=0.1, miss_min_samples=2)
    expected = np.full((5, 3), 2.0)
    measured = np.array([[3.0, 3.0, 3.0],     # top 0.1 m: a flat landmark, nothing below it
                         [3.0, 9.0, 3.0],     # top 0.3 m: 0.25 m seen through, below the top
                         [1.0, 3.0, 3.0],     # top 0.3 m: 0.25 m hidden, only free space above
                         [3.0, 3.0, 2.0],     # top 0.6 m: the ray at 1.0 m ended there
                         [3.0, np.nan, 1.0]])  # top 0.6 m: one sample seen: too few
    top = np.array([0.1, 0.3, 0.3, 0.6, 0.6])
    missing, present = rules.column_misses(expected, measured, prom, top_m=top)
    assert missing.tolist() == [False, True, False, False, False]
    assert present.tolist() == [False, False, False, True, False]
    # Without tops any sample may be the one: the flat landmark's free column is a miss.
    missing, _ = rules.column_misses(expected, measured, prom)
    assert missing.tolist() == [True, True, True, False, False]
