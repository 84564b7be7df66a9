"""Target probabilities: how likely a query's target is the thing asked for.

A target's score (H = cosine x coherence) and confidence say how well a place matches a text and
how sure the map is of the place, not whether the thing exists: asked for something never seen,
the best place still scores. `TargetCalibration` maps them to a probability with a logistic
model, p = 1 / (1 + exp(-(bias + score_weight * score + confidence_weight * confidence))),
fitted on the generated `train` worlds (every present query's LTM top-1, right when it lies
within 0.5 m of the object; every absent query's, never right) by `fit_calibration`. An answer
whose best target is below `threshold` says found: false.

The fitted model ships as `calibration.json` beside this module; `crossmaps eval --suite train
--fit-calibration shared/calibration.json` refits and rewrites it.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

CALIBRATION_FILE = "calibration.json"
DEFAULT_THRESHOLD = 0.5
_L2 = 1e-5
"""Ridge on the weights (not the bias): keeps the fit finite where train separates perfectly."""


class CalibrationError(ValueError):
    """A calibration file or fit that cannot give probabilities."""


@dataclass(frozen=True)
class TargetCalibration:
    """A logistic model of P(target is the thing asked for | score, confidence)."""

    bias: float
    score_weight: float
    confidence_weight: float
    threshold: float = DEFAULT_THRESHOLD
    fitted_on: str = ""
    """What it was fitted on (split and sample counts), for the record."""

    def __post_init__(self) -> None:
        values = (self.bias, self.score_weight, self.confidence_weight)
        if not all(math.isfinite(v) for v in values):
            raise CalibrationError(f"calibration weights must be finite, got {values}")
        if not 0.0 < self.threshold < 1.0:
            raise CalibrationError(f"threshold must lie in (0, 1), got {self.threshold}")

    def probability(self, score: float, confidence: float) -> float:
        """The calibrated probability of one target."""
        z = self.bias + self.score_weight * score + self.confidence_weight * confidence
        return _sigmoid(z)

    def found(self, probability: float) -> bool:
        return probability >= self.threshold

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TargetCalibration:
        unknown = set(data) - {"bias", "score_weight", "confidence_weight", "threshold",
                               "fitted_on"}
        if unknown:
            raise CalibrationError(f"unknown calibration key(s) {', '.join(sorted(unknown))}")
        try:
            return cls(bias=float(data["bias"]), score_weight=float(data["score_weight"]),
                       confidence_weight=float(data["confidence_weight"]),
                       threshold=float(data.get("threshold", DEFAULT_THRESHOLD)),
                       fitted_on=str(data.get("fitted_on", "")))
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"bad calibration: {exc}") from exc


def _sigmoid(z: float) -> float:
    if z >= 0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


def fit_calibration(scores: Sequence[float], confidences: Sequence[float],
                    correct: Sequence[bool], threshold: float = DEFAULT_THRESHOLD,
                    fitted_on: str = "", iterations: int = 50) -> TargetCalibration:
    """Maximum-likelihood logistic regression (Newton's method, a small ridge on the weights)
    of `correct` on (score, confidence)."""
    x = np.column_stack([np.ones(len(scores)), np.asarray(scores, np.float64),
                         np.asarray(confidences, np.float64)])
    y = np.asarray(correct, np.float64)
    if x.shape[0] != y.shape[0] or x.shape[0] < 3:
        raise CalibrationError("need at least 3 samples with a score, confidence and outcome")
    if not np.all(np.isfinite(x)):
        raise CalibrationError("scores and confidences must be finite")
    ridge = np.diag([0.0, _L2, _L2]) * x.shape[0]
    w = np.zeros(3)
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(x @ w)))
        gradient = x.T @ (y - p) - ridge @ w
        hessian = (x * (p * (1.0 - p))[:, None]).T @ x + ridge + 1e-9 * np.eye(3)
        step = np.linalg.solve(hessian, gradient)
        w += step
        if np.max(np.abs(step)) < 1e-10:
            break
    return TargetCalibration(bias=float(w[0]), score_weight=float(w[1]),
                             confidence_weight=float(w[2]), threshold=threshold,
                             fitted_on=fitted_on)


def read_calibration(path: str | Path) -> TargetCalibration:
    """A calibration from a JSON file."""
    try:
        data = json.loads(Path(path).read_text("utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"cannot read calibration {path}: {exc}") from exc
    return TargetCalibration.from_dict(data)


def write_calibration(calibration: TargetCalibration, path: str | Path) -> None:
    Path(path).write_text(json.dumps(calibration.to_dict(), indent=2, sort_keys=True) + "\n",
                          "utf-8")


@functools.cache
def load_calibration() -> TargetCalibration:
    """The shipped calibration (`shared/calibration.json`)."""
    text = (resources.files("crossmaps.shared") / CALIBRATION_FILE).read_text("utf-8")
    try:
        return TargetCalibration.from_dict(json.loads(text))
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"the shipped calibration is not JSON: {exc}") from exc
