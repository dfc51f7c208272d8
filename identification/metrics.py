"""Fit metrics: MAPE (eq. 2-1), RMSE, normalised RMSE and fit %.

Eq. (2-1), ``MAPE = 100 % / n * sum |(yhat_i - y_i) / y_i|``, is undefined where
the measured force crosses zero and explodes near it. :func:`mape` therefore
only counts samples with ``|y_i| >= threshold * max |y|`` of the record (default
5 % of the loop's peak force) and says so; :func:`nrmse` (RMSE over the peak-to-peak
range) is reported beside it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MAPE_THRESHOLD", "fit_percent", "mape", "mape_mask", "nrmse", "rmse"]

MAPE_THRESHOLD = 0.05


def _pair(y, yhat) -> tuple[np.ndarray, np.ndarray]:
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    if y.shape != yhat.shape:
        raise ValueError(f"measured {y.shape} and model {yhat.shape} arrays differ in shape")
    if y.size == 0:
        raise ValueError("metrics need at least one sample")
    return y, yhat


def mape_mask(y, threshold: float = MAPE_THRESHOLD) -> np.ndarray:
    """Samples that eq. (2-1) counts: ``|y| >= threshold * max |y|``."""
    y = np.asarray(y, dtype=float)
    if not 0.0 <= threshold < 1.0:
        raise ValueError(f"MAPE threshold = {threshold}; allowed [0, 1)")
    peak = np.max(np.abs(y))
    return (np.abs(y) >= threshold * peak) & (np.abs(y) > 0.0)


def mape(y, yhat, threshold: float = MAPE_THRESHOLD) -> float:
    """Eq. (2-1) in percent over the samples of :func:`mape_mask`."""
    y, yhat = _pair(y, yhat)
    m = mape_mask(y, threshold)
    return float(100.0 * np.mean(np.abs((yhat[m] - y[m]) / y[m])))


def rmse(y, yhat) -> float:
    """Root mean square error (units of y)."""
    y, yhat = _pair(y, yhat)
    return float(np.sqrt(np.mean((yhat - y) ** 2)))


def nrmse(y, yhat) -> float:
    """RMSE over the peak-to-peak range of y, in percent."""
    y, yhat = _pair(y, yhat)
    span = float(np.max(y) - np.min(y))
    if span <= 0.0:
        raise ValueError("normalised RMSE needs a non-constant measured signal")
    return 100.0 * rmse(y, yhat) / span


def fit_percent(y, yhat) -> float:
    """``100 (1 - |y - yhat| / |y - mean(y)|)`` (100 = perfect, 0 = as good as the mean)."""
    y, yhat = _pair(y, yhat)
    den = float(np.linalg.norm(y - np.mean(y)))
    if den <= 0.0:
        raise ValueError("fit % needs a non-constant measured signal")
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))
