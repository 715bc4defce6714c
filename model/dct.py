"""The orthonormal DCT-II over time, and the last-pose padding that precedes it."""

from __future__ import annotations

import numpy as np


def dct_matrix(frames: int) -> np.ndarray:
    """(frames, frames) orthonormal DCT-II: coefficients = D @ signal, signal = D.T @ coefficients."""
    k = np.arange(frames)[:, None]
    i = np.arange(frames)[None, :]
    matrix = np.sqrt(2.0 / frames) * np.cos(np.pi * (2 * i + 1) * k / (2 * frames))
    matrix[0] /= np.sqrt(2.0)
    return matrix


def padding_indices(observed: int, horizon: int) -> np.ndarray:
    """Frame indices that repeat the last observed pose until `observed + horizon` frames."""
    return np.concatenate([np.arange(observed), np.full(horizon, observed - 1)])
