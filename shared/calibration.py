"""Target probabilities: how likely a query's target is the thing asked for.

A target's score (H = cosine x coherence) and confidence say how well a place matches a text and
how sure the map is of the place, not whether the thing exists: asked for something never seen,
the best place still scores, and an absent class's best place is a near class that is there (a
fridge asked where an oven stands) whose score and confidence are a present one's. The target's
agreement (`shared/negatives.py`: whether the query and the target cell's direction fall on the
same thing of a shipped list of common things) says what the place holds. `TargetCalibration`
maps them to a probability with a logistic model, p = 1 / (1 + exp(-z)), z = bias +
score_weight * score + confidence_weight * confidence + agreement_weight * agreement, fitted on
the generated `train` worlds (every present query's LTM top-1, right when it lies within 0.5 m
of the object; every absent query's, never right) by `fit_calibration`. An answer whose best
target is below `threshold` says found: false.

A target without an agreement (a mapper answering an embedding: it has no text model, so no
phrases to contrast with) takes `without_agreement()`, a model of score and confidence alone
fitted beside it on the same targets (`fallback`). A file without `agreement_weight` (the
two-feature format before wire version 5) still loads, as such a model.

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
    """A logistic model of P(target is the thing asked for | score, confidence[, agreement])."""

    bias: float
    score_weight: float
    confidence_weight: float
    agreement_weight: float | None = None
    """None: a model of score and confidence alone."""
    threshold: float = DEFAULT_THRESHOLD
    fitted_on: str = ""
    """What it was fitted on (split and sample counts), for the record."""
    fallback: TargetCalibration | None = None
    """An agreement model's model of score and confidence alone (`without_agreement`)."""

    def __post_init__(self) -> None:
        values = (self.bias, self.score_weight, self.confidence_weight,
                  self.agreement_weight or 0.0)
        if not all(math.isfinite(v) for v in values):
            raise CalibrationError(f"calibration weights must be finite, got {values}")
        if not 0.0 < self.threshold < 1.0:
            raise CalibrationError(f"threshold must lie in (0, 1), got {self.threshold}")
        if self.fallback is not None and (not self.uses_agreement
                                          or self.fallback.uses_agreement):
            raise CalibrationError("only an agreement model has a fallback, and the fallback "
                                   "takes no agreement")

    @property
    def uses_agreement(self) -> bool:
        return self.agreement_weight is not None

    def without_agreement(self) -> TargetCalibration:
        """The model for targets whose agreement is unknown: this one if it takes none."""
        if self.agreement_weight is None:
            return self
        if self.fallback is None:
            raise CalibrationError("this calibration needs every target's agreement and has "
                                   "no fallback of score and confidence alone")
        return self.fallback

    def probability(self, score: float, confidence: float,
                    agreement: float | None = None) -> float:
        """The calibrated probability of one target (`agreement` ignored by a model of score
        and confidence alone, required by an agreement model)."""
        z = self.bias + self.score_weight * score + self.confidence_weight * confidence
        if self.agreement_weight is not None:
            if agreement is None:
                raise CalibrationError("this calibration needs the target's agreement (or "
                                       "use without_agreement())")
            z += self.agreement_weight * agreement
        return _sigmoid(z)

    def found(self, probability: float) -> bool:
        return probability >= self.threshold

    def to_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in asdict(self).items() if k != "fallback"}
        if self.agreement_weight is None:
            del out["agreement_weight"]
        if self.fallback is not None:
            out["fallback"] = self.fallback.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TargetCalibration:
        if not isinstance(data, Mapping):
            raise CalibrationError("a calibration is a JSON object")
        unknown = set(data) - {"bias", "score_weight", "confidence_weight", "agreement_weight",
                               "threshold", "fitted_on", "fallback"}
        if unknown:
            raise CalibrationError(f"unknown calibration key(s) {', '.join(sorted(unknown))}")
        try:
            fallback = data.get("fallback")
            return cls(bias=float(data["bias"]), score_weight=float(data["score_weight"]),
                       confidence_weight=float(data["confidence_weight"]),
                       agreement_weight=_optional(data.get("agreement_weight")),
                       threshold=float(data.get("threshold", DEFAULT_THRESHOLD)),
                       fitted_on=str(data.get("fitted_on", "")),
                       fallback=None if fallback is None else cls.from_dict(fallback))
        except CalibrationError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"bad calibration: {exc}") from exc


def _optional(value: Any) -> float | None:
    return None if value is None else float(value)


def _sigmoid(z: float) -> float:
    if z >= 0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


def fit_calibration(scores: Sequence[float], confidences: Sequence[float],
                    correct: Sequence[bool], threshold: float = DEFAULT_THRESHOLD,
                    fitted_on: str = "", iterations: int = 50,
                    agreements: Sequence[float] | None = None) -> TargetCalibration:
    """Maximum-likelihood logistic regression (Newton's method, a small ridge on the weights)
    of `correct` on (score, confidence), and each target's agreement where given."""
    columns = [np.ones(len(scores)), np.asarray(scores, np.float64),
               np.asarray(confidences, np.float64)]
    if agreements is not None:
        columns.append(np.asarray(agreements, np.float64).reshape(-1))
    y = np.asarray(correct, np.float64)
    if any(c.shape[0] != y.shape[0] for c in columns) or y.shape[0] < 3:
        raise CalibrationError("need at least 3 samples, each with a score, confidence (and "
                               "agreement) and outcome")
    x = np.column_stack(columns)
    if not np.all(np.isfinite(x)):
        raise CalibrationError("scores, confidences and agreements must be finite")
    features = x.shape[1]
    ridge = np.diag([0.0] + [_L2] * (features - 1)) * x.shape[0]
    w = np.zeros(features)
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(x @ w)))
        gradient = x.T @ (y - p) - ridge @ w
        hessian = (x * (p * (1.0 - p))[:, None]).T @ x + ridge + 1e-9 * np.eye(features)
        step = np.linalg.solve(hessian, gradient)
        w += step
        if np.max(np.abs(step)) < 1e-10:
            break
    return TargetCalibration(
        bias=float(w[0]), score_weight=float(w[1]), confidence_weight=float(w[2]),
        agreement_weight=None if agreements is None else float(w[3]),
        threshold=threshold, fitted_on=fitted_on)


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
