import json

import numpy as np
import pytest

from model.data.expmap_text import rows_to_positions
from model.kinematics import expmap_to_rotmat, forward_kinematics
from model.skeleton import CMU, H36M
from tests.conftest import REFERENCE, require_data

# The exp-map files were made with a float32 epsilon in the axis normalisation; we keep it to match
# them to the hundredth of a mm, so rotations are orthonormal to ~1e-6, not to machine precision.


def test_rotations_are_proper():
    rotations = expmap_to_rotmat(np.random.default_rng(0).normal(size=(100, 3)))
    identity = np.broadcast_to(np.eye(3), (100, 3, 3))
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), identity, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-5)


def test_rotation_about_z_by_a_right_angle():
    rotation = expmap_to_rotmat(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(np.array([1.0, 0.0, 0.0]) @ rotation.T, [0.0, 1.0, 0.0], atol=1e-6)


@pytest.mark.parametrize("skeleton", [H36M, CMU], ids=lambda s: s.name)
def test_every_bone_keeps_its_offset_length_over_frames(skeleton):
    rows = np.random.default_rng(1).normal(scale=0.8, size=(50, skeleton.values_per_frame))
    positions = forward_kinematics(rows, skeleton)
    for joint, parent in enumerate(skeleton.parents):
        if parent >= 0:
            lengths = np.linalg.norm(positions[:, joint] - positions[:, parent], axis=-1)
            np.testing.assert_allclose(lengths, np.linalg.norm(skeleton.offsets_mm[joint]), atol=1e-3)


def test_root_translation_moves_every_joint():
    rows = np.random.default_rng(2).normal(size=(3, 99))
    shifted = rows.copy()
    shifted[:, :3] += [10.0, -5.0, 2.0]
    np.testing.assert_allclose(forward_kinematics(shifted, H36M) - forward_kinematics(rows, H36M),
                               np.broadcast_to([10.0, -5.0, 2.0], (3, 32, 3)), atol=1e-9)


def test_wrong_row_width_is_an_error():
    with pytest.raises(ValueError, match="99"):
        forward_kinematics(np.zeros((2, 98)), H36M)


def test_forward_kinematics_matches_the_independent_reference():
    require_data("h36m", "S1", "walking_1.txt.gz")
    reference = json.loads((REFERENCE / "fk_S1_walking_1_first5.json").read_text())
    rows = np.loadtxt(REFERENCE.parent / "h36m" / "S1" / "walking_1.txt.gz", delimiter=",")[:10]
    positions = rows_to_positions(rows, H36M)
    np.testing.assert_allclose(positions, np.array(reference["frames"]), atol=0.01)
