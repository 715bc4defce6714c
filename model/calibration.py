"""Split conformal radii for predicted joints: how far each joint may be off, at a chosen coverage.

A score is a joint's error norm divided by a scale computed from the observed window (locally adaptive
conformal prediction), per future frame and joint; its finite-sample-corrected quantiles on held-out windows
give radius = quantile x scale for a new window, covering the true position with at least that probability
when windows are exchangeable.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

COVERAGES = (0.5, 0.8, 0.9, 0.95, 0.99)
Scale = Callable[[np.ndarray], np.ndarray]  # observed (windows, frames, joints, 3) mm -> (windows, joints) mm


def conformal_quantile(scores: np.ndarray, coverage: float) -> np.ndarray:
    """The ceil((n + 1) coverage)-th smallest of n scores along axis 0 (inf where that exceeds n): the split
    conformal quantile, whose radius covers a new exchangeable score with probability >= coverage."""
    n = scores.shape[0]
    rank = math.ceil((n + 1) * coverage)
    if rank > n:
        return np.full(scores.shape[1:], np.inf)
    return np.partition(scores, rank - 1, axis=0)[rank - 1]


def _speed(observed: np.ndarray, frames: int) -> np.ndarray:
    """Mean joint speed over the last `frames` observed steps, mm a frame: (windows, joints)."""
    steps = np.linalg.norm(np.diff(observed[:, -frames - 1:], axis=1), axis=-1)
    return steps.mean(axis=1)


def make_scale(kind: str, floor_mm: float) -> Scale:
    """The scales tried (docs/uncertainty.md): 'fixed' (1: plain split conformal), 'speed2' (the last step),
    'speed5' and 'speed9' (mean speed over the last 5 or all 9 steps), each plus a floor in mm a frame;
    'sqrt5' (the square root of speed5 plus the floor) and 'body5' (the mean speed of every joint of the
    window, the whole body's motion, plus the floor)."""
    if kind == "fixed":
        return lambda observed: np.ones(observed.shape[:1] + observed.shape[2:3])
    if kind == "sqrt5":
        return lambda observed: np.sqrt(_speed(observed, 5) + floor_mm)
    if kind == "body5":
        return lambda observed: np.repeat(_speed(observed, 5).mean(axis=1, keepdims=True) + floor_mm,
                                          observed.shape[2], axis=1)
    frames = {"speed2": 1, "speed5": 5, "speed9": 9}[kind]
    return lambda observed: _speed(observed, frames) + floor_mm


def joint_errors(predicted: np.ndarray, future: np.ndarray) -> np.ndarray:
    """(windows, frames, joints, 3) pair -> (windows, frames, joints) error norms, mm."""
    return np.linalg.norm(predicted - future, axis=-1)


def calibrate(errors: np.ndarray, scales: np.ndarray, coverages: tuple[float, ...] = COVERAGES) -> np.ndarray:
    """(windows, frames, joints) errors and (windows, joints) scales -> (levels, frames, joints) score quantiles."""
    scores = errors / scales[:, None, :]
    return np.stack([conformal_quantile(scores, c) for c in coverages])


def coverage_and_width(errors: np.ndarray, scales: np.ndarray, quantiles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """On windows the calibration never saw: (levels, frames) fraction of joints inside their radius, and
    (levels, frames) mean radius in mm (sharpness)."""
    radii = quantiles[:, None] * scales[None, :, None, :]  # (levels, windows, frames, joints)
    inside = errors[None] <= radii
    return inside.mean(axis=(1, 3)), radii.mean(axis=(1, 3))
