"""Euler angles as the literature's MAE computes them: hand-made rotations, both gimbal-lock branches, and
round trips through rotation matrices."""

from __future__ import annotations

import numpy as np
import pytest

from model.kinematics import expmap_to_rotmat
from model.metrics import euler_mae_per_frame
from model.rotations import euler_to_rotmat, rotmat_to_euler


@pytest.mark.parametrize("angle", [0.3, -1.1, 2.5])
def test_rotations_about_one_axis(angle):
    c, s = np.cos(angle), np.sin(angle)
    about_x = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    about_z = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(rotmat_to_euler(about_x), [-angle, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rotmat_to_euler(about_z), [0, 0, -angle], atol=1e-12)
    np.testing.assert_allclose(rotmat_to_euler(expmap_to_rotmat(np.array([angle, 0.0, 0.0]))), [-angle, 0, 0],
                               atol=1e-6)
    assert np.allclose(rotmat_to_euler(np.eye(3)), 0)


def test_both_gimbal_lock_branches():
    up = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # R[0, 2] = 1: E2 = -pi/2, E3 = 0
    down = np.array([[0.0, 0, -1], [0, 1, 0], [1, 0, 0]])  # R[0, 2] = -1: E2 = pi/2, E3 = 0
    np.testing.assert_allclose(rotmat_to_euler(up), [0, -np.pi / 2, 0], atol=1e-12)
    np.testing.assert_allclose(euler_to_rotmat(rotmat_to_euler(up)), up, atol=1e-12)  # the same rotation
    # Martinez et al.'s branch for R[0, 2] = -1 gives E1 = atan2(R01, R02) = pi here, where the rotation's own
    # angle is 0: the literature's MAE is computed with it, so it is kept as it is
    np.testing.assert_allclose(rotmat_to_euler(down), [np.pi, np.pi / 2, 0], atol=1e-12)


def test_round_trips_through_rotation_matrices():
    rng = np.random.default_rng(0)
    q, r = np.linalg.qr(rng.normal(size=(500, 3, 3)))  # random rotations, orthonormal to machine precision
    rotations = q * np.sign(np.diagonal(r, axis1=-2, axis2=-1))[:, None, :]
    rotations[np.linalg.det(rotations) < 0] *= -1
    np.testing.assert_allclose(euler_to_rotmat(rotmat_to_euler(rotations)), rotations, atol=1e-9)
    angles = rng.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(500, 3))
    np.testing.assert_allclose(rotmat_to_euler(euler_to_rotmat(angles)), angles, atol=1e-9)


def test_euler_mae_ignores_global_and_still_dims():
    rng = np.random.default_rng(1)
    truth = rng.normal(scale=0.3, size=(4, 25, 99))
    truth[..., 30:33] = 0.2  # a joint that does not move
    assert np.allclose(euler_mae_per_frame(truth, truth), 0)
    shifted = truth.copy()
    shifted[..., :6] += 1.0  # global translation and rotation: not scored
    shifted[..., 30:33] += 0.5  # a still joint: not scored
    assert np.allclose(euler_mae_per_frame(shifted, truth), 0)
    moved = truth.copy()
    moved[..., 60] += 0.1
    assert np.all(euler_mae_per_frame(moved, truth) > 0)


def test_wrapped_euler_mae_counts_a_crossing_of_pi_as_the_small_rotation_it_is():
    """A joint turning about x towards pi, and a forecast whose last frame overshoots pi by 0.04 rad: 0.07 rad
    from the truth, but its Euler angle lands just under +pi where the truth's is just over -pi. The
    literature's MAE scores the numeric difference (about 2 pi), the wrapped one the rotation between them."""
    truth = np.zeros((1, 10, 99))
    truth[0, :, 60] = np.pi - 0.23 + np.linspace(0.0, 0.2, 10)  # exp-map angle about x; the last is pi - 0.03
    predicted = truth.copy()
    predicted[0, -1, 60] = np.pi + 0.04
    literature = euler_mae_per_frame(predicted, truth)
    wrapped = euler_mae_per_frame(predicted, truth, wrap=True)
    np.testing.assert_allclose(wrapped, [0] * 9 + [0.07], atol=1e-9)
    np.testing.assert_allclose(literature, [0] * 9 + [2 * np.pi - 0.07], atol=1e-9)
