"""Mean per-joint position error, over the used joints and in the papers' 32-joint convention; and the
joint-angle MAE in Euler angles as the literature computes it."""

from __future__ import annotations

import numpy as np

from model.rotations import expmap_rows_to_euler
from model.skeleton import Skeleton

HORIZONS_MS = (80, 160, 320, 400, 560, 1000)
FPS = 25


def horizon_frames(horizon: int) -> dict[int, int]:
    """Milliseconds -> output frame index, for the reporting horizons within `horizon` frames."""
    return {ms: ms * FPS // 1000 - 1 for ms in HORIZONS_MS if ms * FPS // 1000 <= horizon}


def mpjpe_per_frame(predicted: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(windows, frames, joints, 3) pair -> (frames,) mean joint error in the input units."""
    return np.linalg.norm(predicted - target, axis=-1).mean(axis=(0, 2))


def complete_pose(predicted_used: np.ndarray, target_full: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """Used-joint predictions -> full tree: unused joints from the ground truth, twins from their twins."""
    full = target_full.copy()
    full[..., list(skeleton.used_joints), :] = predicted_used
    for joint, twin in skeleton.twins.items():
        full[..., joint, :] = full[..., twin, :]
    return full


def mpjpe_tables(predicted_used: np.ndarray, target_full: np.ndarray, skeleton: Skeleton) -> dict[str, np.ndarray]:
    """Per-frame MPJPE over the used joints ("used") and over the full tree ("full")."""
    target_used = target_full[..., list(skeleton.used_joints), :]
    return {
        "used": mpjpe_per_frame(predicted_used, target_used),
        "full": mpjpe_per_frame(complete_pose(predicted_used, target_full, skeleton), target_full),
    }


def euler_differences(predicted_expmap: np.ndarray, target_expmap: np.ndarray) -> np.ndarray:
    """(windows, frames, values) exp-map rows -> the Euler-angle differences the literature's MAE is taken over
    (Martinez et al. 2017, LTD): every rotation to Euler angles, the global dims (0:6) zeroed, only the dims a
    window's true future moves in (std > 1e-4) kept, the others zero."""
    predicted = expmap_rows_to_euler(np.asarray(predicted_expmap, np.float64))
    target = expmap_rows_to_euler(np.asarray(target_expmap, np.float64))
    predicted[..., :6] = 0.0
    target[..., :6] = 0.0
    moving = target.std(axis=1, keepdims=True) > 1e-4
    return (predicted - target) * moving


def mae_of_differences(differences: np.ndarray, wrap: bool = False) -> np.ndarray:
    """euler_differences -> (frames,) MAE in radians: the Euclidean norm over the dims per frame, the mean over
    windows.

    The literature subtracts the angles as numbers, so an angle just under pi against one just over -pi counts
    as about 2 pi. `wrap` takes each difference on the circle instead, in [-pi, pi): a diagnostic that shows
    when one such crossing decides a comparison; the literature's value is the default."""
    if wrap:
        differences = (differences + np.pi) % (2 * np.pi) - np.pi
    return np.sqrt((differences ** 2).sum(axis=-1)).mean(axis=0)


def euler_mae_per_frame(predicted_expmap: np.ndarray, target_expmap: np.ndarray, wrap: bool = False) -> np.ndarray:
    """(windows, frames, values) exp-map rows -> (frames,) Euler MAE in radians (mae_of_differences)."""
    return mae_of_differences(euler_differences(predicted_expmap, target_expmap), wrap)
