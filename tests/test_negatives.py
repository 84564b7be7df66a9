"""The negative phrases and a target's agreement (shared/negatives.py), and the calibration
that takes it (shared/calibration.py)."""

import json
import math

import numpy as np
import pytest

from crossmaps.shared.calibration import (
    CalibrationError,
    TargetCalibration,
    fit_calibration,
    read_calibration,
    write_calibration,
)
from crossmaps.shared.negatives import NEGATIVE_PHRASES, agreement, phrase_distribution

AXES = np.eye(3)


def test_agreement_by_hand() -> None:
    # Phrases the three axes (scaled: they are normalised), T = 0.5. Their mean m = (1, 1, 1) / 3;
    # centred and normalised, p1 = (2, -1, -1) / sqrt 6, p2 = (-1, 2, -1) / sqrt 6, p3 likewise.
    # q = x: q - m is along p1, cosines (1, -0.5, -0.5), logits (2, -1, -1):
    # a = (e^2, e^-1, e^-1) / (e^2 + 2 / e) = (0.909443, 0.045279, 0.045279).
    # d = (0.6, 0.8, 0): d - m = (0.266667, 0.466667, -0.333333), |d - m| = sqrt 0.4, so the
    # cosines are (0.632456, 1.581139, -2.213594) / (sqrt 0.4 sqrt 6) = (0.258199, 0.645497,
    # -0.903696), logits (0.516398, 1.290994, -1.807392), exp (1.675988, 3.636371, 0.164093):
    # b = (0.306033, 0.664006, 0.029961).
    # a . b = 0.278320 + 0.030065 + 0.001357 = 0.309742; ln = -1.172015.
    got = agreement(np.array([2.0, 0.0, 0.0]), np.array([0.6, 0.8, 0.0]), AXES * 3.0, 0.5)
    assert got == pytest.approx(-1.172015, abs=1e-4)
    a, b = phrase_distribution(np.array([[1.0, 0.0, 0.0], [0.6, 0.8, 0.0]]), AXES, 0.5)
    assert a == pytest.approx([0.909443, 0.045279, 0.045279], abs=1e-5)
    assert b == pytest.approx([0.306033, 0.664006, 0.029961], abs=1e-5)


def test_a_cell_and_a_query_on_the_same_phrase_agree_more_than_on_different_ones() -> None:
    same = agreement(np.array([1.0, 0.1, 0.0]), np.array([0.9, 0.0, 0.1]), AXES)
    other = agreement(np.array([1.0, 0.1, 0.0]), np.array([0.1, 0.9, 0.0]), AXES)
    assert same > math.log(0.9) > math.log(0.1) > other


def test_an_empty_direction_and_bad_input() -> None:
    # A zero direction: the cell's distribution uniform, so a . b = 1 / N.
    assert agreement(np.array([1.0, 0.0, 0.0]), np.zeros(3), AXES) == pytest.approx(
        math.log(1 / 3))
    with pytest.raises(ValueError, match="width"):
        agreement(np.ones(3), np.ones(4), AXES)
    with pytest.raises(ValueError):
        agreement(np.zeros(3), np.ones(3), AXES)
    with pytest.raises(ValueError):
        phrase_distribution(np.ones((1, 3)), AXES, temperature=0.0)


def test_the_phrase_list_is_general_and_says_how_much_names_the_simulator() -> None:
    from crossmaps.tools.evaluation import general_phrases, simulator_overlap

    assert len(set(NEGATIVE_PHRASES)) == len(NEGATIVE_PHRASES) >= 300
    named = simulator_overlap()
    assert "a chair" in named and "a freezer" in named  # a class, a class's paraphrase
    assert "a tree" not in named and "stuff" not in named
    assert len(named) < len(NEGATIVE_PHRASES) / 4
    assert set(general_phrases()) == set(NEGATIVE_PHRASES) - set(named)


# ---------------------------------------------------------------------------------------------
# The calibration with the agreement.


def _agreement_model(**changes: object) -> TargetCalibration:
    plain = TargetCalibration(bias=-1.0, score_weight=2.0, confidence_weight=0.5, threshold=0.4)
    values = dict(bias=0.5, score_weight=2.0, confidence_weight=-1.0, agreement_weight=0.25,
                  threshold=0.6, fitted_on="train: x", fallback=plain)
    return TargetCalibration(**(values | changes))  # type: ignore[arg-type]


def test_an_agreement_probability_by_hand() -> None:
    model = _agreement_model()
    # z = 0.5 + 2 * 0.25 - 1 * 0.5 + 0.25 * -2 = 0
    assert model.probability(0.25, 0.5, -2.0) == pytest.approx(0.5)
    with pytest.raises(CalibrationError, match="agreement"):
        model.probability(0.25, 0.5)
    # Without an agreement, the fallback: z = -1 + 2 * 0.25 + 0.5 * 0.5 = -0.25
    assert model.without_agreement().probability(0.25, 0.5) == pytest.approx(
        1.0 / (1.0 + math.exp(0.25)))
    assert model.without_agreement().threshold == 0.4 and model.threshold == 0.6


def test_agreement_models_are_whole() -> None:
    with pytest.raises(CalibrationError, match="fallback"):
        _agreement_model(agreement_weight=None)  # a fallback of its own
    with pytest.raises(CalibrationError, match="fallback"):
        _agreement_model(fallback=_agreement_model(fallback=None))
    with pytest.raises(CalibrationError, match="fallback"):
        _agreement_model(fallback=None).without_agreement()
    with pytest.raises(CalibrationError, match="finite"):
        _agreement_model(agreement_weight=math.inf)


def test_the_two_feature_format_still_loads_and_the_new_one_round_trips(tmp_path) -> None:
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"bias": -28.9, "confidence_weight": 20.8, "score_weight": 15.8,
                               "fitted_on": "train: 42 worlds", "threshold": 0.44}))
    plain = read_calibration(old)
    assert not plain.uses_agreement and plain.without_agreement() is plain
    # A two-feature model ignores an agreement.
    assert plain.probability(0.5, 0.9, -1.0) == plain.probability(0.5, 0.9)
    new = tmp_path / "new.json"
    write_calibration(_agreement_model(), new)
    assert read_calibration(new) == _agreement_model()
    assert "fallback" in json.loads(new.read_text())
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"bias": 0, "score_weight": 0, "confidence_weight": 0,
                               "cosine_weight": 1.0}))
    with pytest.raises(CalibrationError, match="unknown"):
        read_calibration(bad)
    bad.write_text(json.dumps({"bias": 0, "score_weight": 0, "confidence_weight": 0,
                               "fallback": [1, 2]}))
    with pytest.raises(CalibrationError):
        read_calibration(bad)


def test_a_fit_with_agreements_learns_their_weight() -> None:
    # Scores and confidences tell nothing; the agreement tells right from wrong.
    rng = np.random.default_rng(1)
    values = np.r_[rng.normal(-4.0, 0.5, 200), rng.normal(-1.0, 0.5, 200)]
    correct = np.r_[np.zeros(200, bool), np.ones(200, bool)]
    fitted = fit_calibration(np.full(400, 0.5), np.full(400, 1.0), correct, agreements=values)
    assert fitted.uses_agreement and fitted.agreement_weight > 0
    assert (fitted.probability(0.5, 1.0, -4.0) < 0.05 < 0.95
            < fitted.probability(0.5, 1.0, -1.0))
    with pytest.raises(CalibrationError):
        fit_calibration([0.5] * 4, [1.0] * 4, [True, False] * 2, agreements=values[:3])
