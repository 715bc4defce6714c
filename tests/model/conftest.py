"""Fixtures of the model tests."""

from __future__ import annotations

import pytest

from tests.model.test_data import write_motion


@pytest.fixture
def synthetic_root(tmp_path):
    """Random exp-map files laid out like Human3.6M (one action), for runs without the real data."""
    for subject in ("S1", "S6", "S7", "S8", "S9", "S11"):
        folder = tmp_path / "h36m" / subject
        folder.mkdir(parents=True)
        for sub in (1, 2):
            write_motion(folder / f"walking_{sub}.txt.gz", 420, 99, seed=10 * int(subject[1:]) + sub)
    return tmp_path
