"""Angle models' poses: exp-map (axis-angle) vectors in radians in and out, joint positions by forward kinematics.

The network sees the moving exp-map dimensions of one row (the card's `angles.dims`); every other value of
the row is held at the card's fixed value, which is what the training data holds there (the global
translation and rotation are zero: the model frame). Positions come from the card's skeleton, in numpy.
"""

from __future__ import annotations

import numpy as np

from service.core.card import ModelCard
from service.core.errors import InvalidPoses
from service.core.frames import MAX_WORLD_MM, MM_PER, PoseFormat, check_finite, check_values
from service.core.kinematics import forward_kinematics_tree


def _joint_columns(card: ModelCard) -> np.ndarray:
    """Row columns of the model layout's joints, joint-major then x, y, z."""
    return (3 + 3 * np.asarray(card.used_joints)[:, None] + np.arange(3)).reshape(-1)


def angles_in(poses: np.ndarray, fmt: PoseFormat, card: ModelCard) -> np.ndarray:
    """(n, joints_in, 3) exp-maps (rad) -> (n, nodes) float32 network rows; bad input raises InvalidPoses.

    Layout "model": the card's joints in its order; otherwise the whole row as triplets (the first one the
    root translation in mm, which the model frame drops, as it drops the root rotation).
    """
    angles = card.expmap
    whole = fmt.layout != "model"
    expected = fmt.joints_in(card)
    if poses.ndim != 3 or poses.shape[1:] != (expected, 3):
        raise InvalidPoses(f"expected exp-maps of shape [frames][{expected}][3] for layout {fmt.layout}, "
                           f"got {list(poses.shape)}")
    check_finite(poses)
    if whole:  # the root translation, in mm, is bounded as world positions are
        check_values(poses[:, 0], MAX_WORLD_MM)
    rotations = poses[:, 1:] if whole else poses
    longest = np.linalg.norm(rotations, axis=-1).max(initial=0.0)
    if angles.max_rotation_rad is not None and longest > angles.max_rotation_rad:
        raise InvalidPoses(f"an exp-map vector is {longest:.3f} rad long; model {card.name} takes rotations of at "
                           f"most {angles.max_rotation_rad:.4f} rad (wrapped axis-angle vectors)")
    if whole:
        rows = poses.reshape(len(poses), -1)
    else:
        rows = np.zeros((len(poses), angles.values_per_frame))
        rows[:, _joint_columns(card)] = poses.reshape(len(poses), -1)
    return rows[:, np.asarray(angles.dims)].astype(np.float32)


def whole_rows(future: np.ndarray, card: ModelCard) -> np.ndarray:
    """(T, nodes) predicted dims -> (T, values_per_frame) exp-map rows, the other values held fixed."""
    angles = card.expmap
    rows = np.repeat(angles.fixed_row[None], len(future), axis=0)
    rows[:, np.asarray(angles.dims)] = future
    return rows


def angles_out(rows: np.ndarray, layout: str, card: ModelCard) -> np.ndarray:
    """(T, values_per_frame) rows -> (T, joints_out, 3) float32 exp-maps in the request's layout."""
    if layout == "model":
        rows = rows[:, _joint_columns(card)]
    return np.ascontiguousarray(rows.reshape(len(rows), -1, 3), np.float32)


def positions_out(rows: np.ndarray, units: str, card: ModelCard) -> np.ndarray:
    """(T, values_per_frame) rows -> (T, full_tree_joints, 3) float32 root-relative positions in `units`."""
    positions = forward_kinematics_tree(rows, card.full_tree_parents, card.bone_offsets_mm)
    return (positions / MM_PER[units]).astype(np.float32)
