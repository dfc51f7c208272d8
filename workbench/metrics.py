"""Performance metrics: RMS, peak, reduction ratio (eq. 13), PSD, ISO 2631-1 Wk."""

from __future__ import annotations

import numpy as np
import scipy.signal

__all__ = [
    "WK_PARAMETERS",
    "peak",
    "psd",
    "reduction_ratio",
    "rms",
    "wk_response",
    "wk_weighted_rms",
]


def rms(x) -> float:
    """Root mean square of a signal."""
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x**2)))


def peak(x) -> float:
    """Largest absolute value of a signal."""
    return float(np.max(np.abs(np.asarray(x, dtype=float))))


def reduction_ratio(passive: float, semi_active: float) -> float:
    """Eq. (13): ``(p0 - pn) / p0 * 100`` [%]; positive means improvement."""
    if passive == 0:
        raise ValueError("reduction ratio undefined for a passive value of 0")
    return (passive - semi_active) / passive * 100.0


def psd(x, fs: float, nperseg: int | None = None):
    """One-sided Welch PSD (Hann window, 50 % overlap); returns ``(f [Hz], Pxx [unit^2/Hz])``."""
    x = np.asarray(x, dtype=float)
    if nperseg is None:
        nperseg = min(len(x), int(2 ** np.floor(np.log2(max(len(x) // 8, 16)))))
    return scipy.signal.welch(x, fs=fs, nperseg=nperseg, detrend="constant")


# ISO 2631-1:1997 Annex A (also ISO 8041 Table 3.1): Wk, vertical whole-body vibration.
WK_PARAMETERS = {
    "f1": 0.4,
    "f2": 100.0,
    "f3": 12.5,
    "f4": 12.5,
    "q4": 0.63,
    "f5": 2.37,
    "q5": 0.91,
    "f6": 3.35,
    "q6": 0.91,
}


def wk_response(f) -> np.ndarray:
    """Complex Wk weighting ``H_h H_l H_t H_s`` at frequencies ``f`` [Hz] (ISO 2631-1 Annex A)."""
    p_ = WK_PARAMETERS
    s = 2j * np.pi * np.asarray(f, dtype=float)
    w1, w2, w3, w4, w5, w6 = (2 * np.pi * p_[k] for k in ("f1", "f2", "f3", "f4", "f5", "f6"))
    with np.errstate(divide="ignore", invalid="ignore"):
        hh = 1.0 / (1.0 + np.sqrt(2.0) * w1 / s + (w1 / s) ** 2)
    hh = np.where(s == 0, 0.0, hh)
    hl = 1.0 / (1.0 + np.sqrt(2.0) * s / w2 + (s / w2) ** 2)
    ht = (1.0 + s / w3) / (1.0 + s / (p_["q4"] * w4) + (s / w4) ** 2)
    hs = (1.0 + s / (p_["q5"] * w5) + (s / w5) ** 2) / (1.0 + s / (p_["q6"] * w6) + (s / w6) ** 2)
    return hh * hl * ht * hs * (w5 / w6) ** 2


def wk_weighted_rms(a, fs: float) -> float:
    """Wk-weighted RMS acceleration [m/s^2], weighting applied in the frequency domain.

    The signal's mean is removed (Wk has zero gain at 0 Hz); the one-sided spectrum
    is weighted and transformed back, and the RMS is taken of that weighted signal.
    """
    a = np.asarray(a, dtype=float)
    a = a - a.mean()
    spec = np.fft.rfft(a)
    f = np.fft.rfftfreq(len(a), 1.0 / fs)
    weighted = np.fft.irfft(spec * wk_response(f), n=len(a))
    return rms(weighted)
