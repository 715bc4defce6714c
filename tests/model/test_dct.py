import numpy as np

from model.dct import dct_matrix, padding_indices


def test_dct_is_orthonormal_and_inverts():
    for frames in (20, 35):
        d = dct_matrix(frames)
        np.testing.assert_allclose(d @ d.T, np.eye(frames), atol=1e-12)
        signal = np.random.default_rng(0).normal(size=(frames, 66))
        np.testing.assert_allclose(d.T @ (d @ signal), signal, atol=1e-10)


def test_dct_of_a_constant_is_only_the_first_coefficient():
    coefficients = dct_matrix(20) @ np.full(20, 3.0)
    assert abs(coefficients[0] - 3.0 * np.sqrt(20)) < 1e-9
    np.testing.assert_allclose(coefficients[1:], 0.0, atol=1e-9)


def test_padding_repeats_the_last_observed_pose():
    np.testing.assert_array_equal(padding_indices(10, 5), [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 9, 9, 9])
    assert len(padding_indices(10, 25)) == 35
