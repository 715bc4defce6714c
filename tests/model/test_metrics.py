import numpy as np

from model.metrics import complete_pose, horizon_frames, mpjpe_per_frame, mpjpe_tables
from model.skeleton import H36M


def test_mpjpe_of_a_known_offset():
    target = np.zeros((2, 3, 4, 3))
    predicted = target.copy()
    predicted[..., 0] = 3.0
    predicted[..., 1] = 4.0  # every joint 5 mm off
    np.testing.assert_allclose(mpjpe_per_frame(predicted, target), [5.0, 5.0, 5.0])


def test_mpjpe_averages_joints_then_windows():
    target = np.zeros((2, 1, 2, 3))
    predicted = target.copy()
    predicted[0, 0, 0, 2] = 10.0  # one joint of one window 10 mm off
    assert mpjpe_per_frame(predicted, target)[0] == 10.0 / 4


def test_full_tree_takes_unused_from_truth_and_twins_from_twins():
    rng = np.random.default_rng(1)
    target = rng.normal(size=(1, 1, 32, 3))
    predicted_used = target[..., list(H36M.used_joints), :] + 1.0
    full = complete_pose(predicted_used, target, H36M)
    for joint in H36M.constant_joints:
        np.testing.assert_array_equal(full[..., joint, :], target[..., joint, :])
    for joint, twin in H36M.twins.items():
        np.testing.assert_array_equal(full[..., joint, :], full[..., twin, :])
    tables = mpjpe_tables(predicted_used, target, H36M)
    np.testing.assert_allclose(tables["used"], [np.sqrt(3.0)])
    moved = 22 + sum(1 for twin in H36M.twins.values() if twin in H36M.used_joints)
    # the full-tree error counts twins of used joints as wrong too, and the truth's twins as they are
    assert tables["full"][0] < tables["used"][0]
    assert moved > 22


def test_horizon_frames_are_the_papers_output_indices():
    assert horizon_frames(10) == {80: 1, 160: 3, 320: 7, 400: 9}
    assert horizon_frames(25) == {80: 1, 160: 3, 320: 7, 400: 9, 560: 13, 1000: 24}
