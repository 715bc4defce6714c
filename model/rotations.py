"""Rotation conversions for joint-angle metrics: exp-map -> rotation matrix -> Euler angles, as Martinez et al.
(2017) compute them for the literature's MAE (and LTD and MGCN after them)."""

from __future__ import annotations

import numpy as np

from model.kinematics import expmap_to_rotmat


def rotmat_to_euler(rotations: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) Euler angles (radians) by Martinez et al.'s rotmat2euler.

    At gimbal lock (R[0, 2] = +-1) the third angle is set to 0 and E1 = atan2(R01, R02); for R02 = -1 that is
    Martinez's formula, not the rotation's own angle (atan2(-R01, -R02)), kept so that MAE values match the
    literature's. Elsewhere E2 = -asin(R[0, 2]) and E1, E3 follow from the last column and the first row.
    """
    r = np.asarray(rotations, dtype=np.float64)
    r02 = r[..., 0, 2]
    locked_up, locked_down = r02 == 1.0, r02 == -1.0
    delta = np.arctan2(r[..., 0, 1], r02)
    e2 = -np.arcsin(np.clip(r02, -1.0, 1.0))
    cos_e2 = np.where(locked_up | locked_down, 1.0, np.cos(e2))
    e1 = np.arctan2(r[..., 1, 2] / cos_e2, r[..., 2, 2] / cos_e2)
    e3 = np.arctan2(r[..., 0, 1] / cos_e2, r[..., 0, 0] / cos_e2)
    e1 = np.where(locked_down, delta, np.where(locked_up, delta, e1))
    e2 = np.where(locked_down, np.pi / 2, np.where(locked_up, -np.pi / 2, e2))
    e3 = np.where(locked_up | locked_down, 0.0, e3)
    return np.stack([e1, e2, e3], axis=-1)


def euler_to_rotmat(euler: np.ndarray) -> np.ndarray:
    """(..., 3) Euler angles -> (..., 3, 3) = Rx(-E1) Ry(-E2) Rz(-E3), i.e. (Rz(E3) Ry(E2) Rx(E1)) transposed:
    the matrix whose angles rotmat_to_euler reads back (row-vector convention, as the exp-map files)."""
    e = np.asarray(euler, dtype=np.float64)
    c, s = np.cos(-e), np.sin(-e)
    one, zero = np.ones_like(c[..., 0]), np.zeros_like(c[..., 0])

    def matrix(rows: list[list[np.ndarray]]) -> np.ndarray:
        return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)

    about_x = matrix([[one, zero, zero], [zero, c[..., 0], -s[..., 0]], [zero, s[..., 0], c[..., 0]]])
    about_y = matrix([[c[..., 1], zero, s[..., 1]], [zero, one, zero], [-s[..., 1], zero, c[..., 1]]])
    about_z = matrix([[c[..., 2], -s[..., 2], zero], [s[..., 2], c[..., 2], zero], [zero, zero, one]])
    return about_x @ about_y @ about_z


def expmap_rows_to_euler(rows: np.ndarray) -> np.ndarray:
    """(..., 33 * 3) exp-map rows (root translation, then 32 rotations) -> (..., 99) with every rotation
    triplet as Euler angles and the translation kept, the layout the literature's MAE is computed on."""
    triplets = rows.reshape(*rows.shape[:-1], -1, 3)
    euler = rotmat_to_euler(expmap_to_rotmat(triplets[..., 1:, :]))
    return np.concatenate([triplets[..., :1, :], euler], axis=-2).reshape(rows.shape)
