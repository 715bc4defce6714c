"""Exp-map rotations and forward kinematics in numpy: shared by training (model/) and serving, which has no torch."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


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


def forward_kinematics_tree(rows: np.ndarray, parents: Sequence[int], offsets_mm: np.ndarray) -> np.ndarray:
    """(frames, 3 + 3 * joints) exp-map rows -> (frames, joints, 3) positions in mm.

    Row vectors times rotations, parent-to-child composition, as the exp-map files were made (parents come
    before their children). The root's translation (the first 3 values) is added; zero it for root-relative poses.
    """
    joints = len(parents)
    if rows.ndim != 2 or rows.shape[1] != 3 + 3 * joints:
        raise ValueError(f"expected (frames, {3 + 3 * joints}) rows, got {rows.shape}")
    frames = rows.shape[0]
    rotations_local = expmap_to_rotmat(rows[:, 3:].reshape(frames, joints, 3))
    positions = np.zeros((frames, joints, 3))
    rotations = np.zeros_like(rotations_local)
    for joint, parent in enumerate(parents):
        if parent == -1:
            positions[:, joint] = offsets_mm[joint] + rows[:, :3]
            rotations[:, joint] = rotations_local[:, joint]
        else:
            positions[:, joint] = offsets_mm[joint] @ rotations[:, parent] + positions[:, parent]
            rotations[:, joint] = rotations_local[:, joint] @ rotations[:, parent]
    return positions
