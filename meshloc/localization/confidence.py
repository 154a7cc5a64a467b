"""A calibrated confidence per fix: P(the pose is within the middle threshold, (2 m, 5°)).

A logistic model over :func:`meshloc.localization.verify.confidence_features` (log inliers,
inlier ratio, median reprojection error, coverage, and, when measured, the distance to the
prior in prior sigmas and the re-render agreement). Its coefficients are fitted by
``benchmarks/calibrate_confidence.py`` on generated cities that no reported figure uses and
stored in :mod:`meshloc.localization.confidence_model` (a versioned constant: nothing is
downloaded). One model per set of inputs: a query without a prior, or a run without the
re-render, gets the model fitted without them.

:func:`fit_logistic` is the fit (Newton / IRLS with a small L2 penalty, numpy only), with the
coefficient of ``log_inliers`` kept >= 0 so that more inliers never lower the confidence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from meshloc.errors import MeshlocError

TARGET = (2.0, 5.0)  # (metres, degrees): a fix's confidence is P(within this)


@dataclass(frozen=True)
class ConfidenceModel:
    """``p = sigmoid(intercept + sum coef[i] * (x[i] - mean[i]) / scale[i])``."""

    features: tuple[str, ...]
    coef: tuple[float, ...]
    intercept: float
    mean: tuple[float, ...]
    scale: tuple[float, ...]

    def __post_init__(self) -> None:
        n = len(self.features)
        if not (len(self.coef) == len(self.mean) == len(self.scale) == n):
            raise MeshlocError(f"confidence model: {n} features but {len(self.coef)} coefficients")
        if any(not s > 0 for s in self.scale):
            raise MeshlocError("confidence model: feature scales must be positive")

    def predict(self, x: Mapping[str, float]) -> float:
        z = self.intercept + sum(c * (float(x[f]) - m) / s
                                 for f, c, m, s in zip(self.features, self.coef, self.mean, self.scale))
        return _sigmoid(z)

    def to_dict(self) -> dict[str, Any]:
        return {"features": list(self.features), "coef": list(self.coef), "intercept": self.intercept,
                "mean": list(self.mean), "scale": list(self.scale)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ConfidenceModel":
        return cls(tuple(d["features"]), tuple(float(v) for v in d["coef"]), float(d["intercept"]),
                   tuple(float(v) for v in d["mean"]), tuple(float(v) for v in d["scale"]))


def _sigmoid(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))


def stored_models() -> dict[str, ConfidenceModel]:
    """The package's fitted models, keyed by their sorted feature names joined with ``+``."""
    from meshloc.localization.confidence_model import MODELS

    out = {}
    for d in MODELS["models"]:
        m = ConfidenceModel.from_dict(d)
        out["+".join(sorted(m.features))] = m
    return out


def model_for(features: Mapping[str, float], models: Mapping[str, ConfidenceModel]) -> ConfidenceModel | None:
    """The model whose inputs are exactly the measured ones, else the largest one they cover."""
    key = "+".join(sorted(features))
    if key in models:
        return models[key]
    usable = [m for m in models.values() if set(m.features) <= set(features)]
    return max(usable, key=lambda m: len(m.features)) if usable else None


def confidence(features: Mapping[str, float], models: Mapping[str, ConfidenceModel] | None = None) -> float | None:
    """P(within (2 m, 5°)) of a fix with these :func:`~meshloc.localization.verify.confidence_features`."""
    m = model_for(features, stored_models() if models is None else models)
    return None if m is None else m.predict(features)


def fit_logistic(X: np.ndarray, y: np.ndarray, names: Sequence[str], l2: float = 1e-2,
                 nonneg: Sequence[str] = ("log_inliers",), iterations: int = 100) -> ConfidenceModel:
    """Logistic regression on standardised ``X`` (n, d) -> labels ``y`` in {0, 1}.

    Features named in ``nonneg`` whose coefficient comes out negative are fixed at 0 and the
    rest refitted (a monotone model in them)."""
    X = np.asarray(X, np.float64)
    y = np.asarray(y, np.float64)
    mean, scale = X.mean(0), X.std(0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Z = (X - mean) / scale
    free = np.ones(X.shape[1], bool)
    while True:
        w = _irls(Z[:, free], y, l2, iterations)
        coef = np.zeros(X.shape[1])
        coef[free] = w[1:]
        bad = [i for i, n in enumerate(names) if n in nonneg and free[i] and coef[i] < 0]
        if not bad:
            break
        free[bad] = False
    return ConfidenceModel(tuple(names), tuple(float(c) for c in coef), float(w[0]),
                           tuple(float(v) for v in mean), tuple(float(v) for v in scale))


def _irls(Z: np.ndarray, y: np.ndarray, l2: float, iterations: int) -> np.ndarray:
    A = np.column_stack([np.ones(len(Z)), Z])
    w = np.zeros(A.shape[1])
    P = l2 * np.eye(A.shape[1])
    P[0, 0] = 0.0  # the intercept is not penalised
    for _ in range(iterations):
        p = 1 / (1 + np.exp(-np.clip(A @ w, -30, 30)))
        g = A.T @ (p - y) + P @ w
        H = (A * (p * (1 - p))[:, None]).T @ A + P + 1e-9 * np.eye(A.shape[1])
        step = np.linalg.solve(H, g)
        w -= step
        if np.max(np.abs(step)) < 1e-8:
            break
    return w


def expected_calibration_error(conf: Sequence[float], correct: Sequence[bool], n_bins: int = 10
                               ) -> tuple[float, list[dict[str, float]]]:
    """ECE (bin-size-weighted |accuracy - mean confidence| over equal-width bins) and the bins
    (``lo, hi, n, confidence, accuracy``; empty bins left out)."""
    c = np.asarray(conf, np.float64)
    a = np.asarray(correct, bool)
    if not len(c):
        return float("nan"), []
    edges = np.linspace(0, 1, n_bins + 1)
    idx = np.clip(np.digitize(c, edges[1:-1]), 0, n_bins - 1)
    bins, ece = [], 0.0
    for b in range(n_bins):
        sel = idx == b
        if not sel.any():
            continue
        mc, ma = float(c[sel].mean()), float(a[sel].mean())
        ece += sel.sum() / len(c) * abs(ma - mc)
        bins.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "n": int(sel.sum()),
                     "confidence": mc, "accuracy": ma})
    return float(ece), bins
