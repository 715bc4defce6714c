import numpy as np
import pytest

from service.core.errors import InvalidPoses
from service.core.frames import Z_UP_TO_Y_UP, PoseFormat, _rot_y, from_model_frame, to_model_frame


@pytest.fixture
def card(registry):
    return registry.resolve(None, 10).card


def rest_pose_sequence(card, frames: int) -> np.ndarray:
    """Full-tree root-relative poses whose hips lie along +x, like the training data."""
    full = np.zeros((frames, card.full_tree_joints, 3))
    for joint, position in card.constant_joints_mm.items():
        full[:, joint] = position
    rng = np.random.default_rng(0)
    full[:, list(card.used_joints)] = rng.normal(scale=300, size=(1, card.joints, 3)) + np.arange(frames)[:, None, None]
    for joint, twin in card.twins.items():
        full[:, joint] = full[:, twin]
    return full


def test_world_frame_removes_and_restores_root_and_heading(card):
    local = rest_pose_sequence(card, 10)
    headings = 0.3 + 0.05 * np.arange(12)
    roots = np.array([100.0, 0.0, -50.0]) + np.arange(12)[:, None] * np.array([20.0, 1.0, -10.0])
    extended = np.concatenate([local, local[-1:].repeat(2, 0)])
    world = np.einsum("njc,ndc->njd", extended, _rot_y(headings)) + roots[:, None]
    fmt = PoseFormat(layout="h36m32", frame="world")
    rows, motion = to_model_frame(world[:10], fmt, card)
    np.testing.assert_allclose(rows.reshape(10, -1, 3), local[:, list(card.used_joints)], atol=1e-3)
    np.testing.assert_allclose(motion[:, 3], headings[:10], atol=1e-9)
    future = np.repeat(rows[-1:], 2, axis=0)
    restored = from_model_frame(future, fmt, card, motion)
    np.testing.assert_allclose(restored, world[10:12], atol=1e-2)  # constant-velocity extrapolation is exact here


def test_z_up_poses_are_the_y_up_ones_turned_and_come_back_z_up(card):
    """ROS REP 103 (x forward, y left, z up): the model sees the same rows, and the answer is turned back."""
    local = rest_pose_sequence(card, 10)
    roots = np.array([100.0, 0.0, -50.0]) + np.arange(10)[:, None] * np.array([20.0, 1.0, -10.0])
    y_up = np.einsum("njc,ndc->njd", local, _rot_y(0.3 + 0.05 * np.arange(10))) + roots[:, None]
    z_up = y_up @ Z_UP_TO_Y_UP  # each point p -> R.T p
    assert np.allclose(z_up[..., 2], y_up[..., 1])  # height is z
    y_fmt, z_fmt = PoseFormat(layout="h36m32", frame="world"), PoseFormat(layout="h36m32", frame="world", up="z")
    (y_rows, y_motion), (z_rows, z_motion) = to_model_frame(y_up, y_fmt, card), to_model_frame(z_up, z_fmt, card)
    np.testing.assert_allclose(z_rows, y_rows, atol=1e-3)
    np.testing.assert_allclose(z_motion[:, 3], y_motion[:, 3], atol=1e-9)
    future = np.repeat(y_rows[-1:], 3, axis=0)
    np.testing.assert_allclose(from_model_frame(future, z_fmt, card, z_motion),
                               from_model_frame(future, y_fmt, card, y_motion) @ Z_UP_TO_Y_UP, atol=1e-2)
    with pytest.raises(InvalidPoses, match="up 'z' is for world-frame poses"):
        PoseFormat(layout="h36m32", up="z").check(card)


def test_units_and_layout(card):
    local = rest_pose_sequence(card, 3)
    rows_mm, _ = to_model_frame(local, PoseFormat(layout="h36m32"), card)
    rows_m, _ = to_model_frame(local / 1000, PoseFormat(units="m", layout="h36m32"), card)
    np.testing.assert_allclose(rows_m, rows_mm, atol=1e-3)
    back = from_model_frame(rows_mm, PoseFormat(units="m", layout="h36m32"), card)
    np.testing.assert_allclose(back, local / 1000, atol=1e-6)


def test_bad_poses(card):
    with pytest.raises(InvalidPoses) as joints:  # the message names both shapes, in joints
        to_model_frame(np.zeros((10, 21, 3)), PoseFormat(), card)
    assert str(joints.value) == ("expected poses of shape [frames][22][3] (22 joints x 3 for layout model), got "
                                 "21 joints, shape [10][21][3]")
    with pytest.raises(InvalidPoses, match=r"\(32 joints x 3 for layout h36m32\), got shape \[4\]\[32\]\[2\]$"):
        to_model_frame(np.zeros((4, 32, 2)), PoseFormat(layout="h36m32"), card)
    with pytest.raises(InvalidPoses, match="NaN"):
        to_model_frame(np.full((10, 22, 3), np.nan), PoseFormat(), card)
    with pytest.raises(InvalidPoses, match="beyond"):
        to_model_frame(np.full((10, 22, 3), 2e4), PoseFormat(), card)
    with pytest.raises(InvalidPoses, match="does not fit"):
        PoseFormat(layout="cmu38").check(card)
