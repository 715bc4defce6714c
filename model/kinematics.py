"""Exp-map text rows -> joint positions (mm), vectorised over frames."""

from __future__ import annotations

import numpy as np

from model.skeleton import Skeleton


def expmap_to_rotmat(expmap: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for (..., 3) exp-maps -> (..., 3, 3) rotation matrices."""
    theta = np.linalg.norm(expmap, axis=-1, keepdims=True)
    axis = expmap / (theta + np.finfo(np.float32).eps)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    skew = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(*x.shape, 3, 3)
    theta = theta[..., None]
    eye = np.eye(3, dtype=expmap.dtype)
    return eye + np.sin(theta) * skew + (1.0 - np.cos(theta)) * (skew @ skew)


def forward_kinematics(rows: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(frames, values_per_frame) exp-map rows -> (frames, joints, 3) positions in mm.

    Row vectors times rotations, parent-to-child composition, as the exp-map files were made.
    The root's translation (first 3 values) is added; zero it beforehand for root-relative poses.
    """
    if rows.ndim != 2 or rows.shape[1] != skeleton.values_per_frame:
        raise ValueError(f"expected (frames, {skeleton.values_per_frame}) rows, got {rows.shape}")
    frames = rows.shape[0]
    rotations_local = expmap_to_rotmat(rows[:, 3:].reshape(frames, skeleton.num_joints, 3))
    positions = np.zeros((frames, skeleton.num_joints, 3))
    rotations = np.zeros_like(rotations_local)
    for joint, parent in enumerate(skeleton.parents):
        if parent == -1:
            positions[:, joint] = skeleton.offsets_mm[joint] + rows[:, :3]
            rotations[:, joint] = rotations_local[:, joint]
        else:
            positions[:, joint] = skeleton.offsets_mm[joint] @ rotations[:, parent] + positions[:, parent]
            rotations[:, joint] = rotations_local[:, joint] @ rotations[:, parent]
    return positions
