"""Shared fixtures: the real data folder when present, else a clear skip."""

from __future__ import annotations

from pathlib import Path

import pytest

from model.data import default_data_root

DATA_ROOT = default_data_root()
REFERENCE = DATA_ROOT / "reference"


def require_data(*parts: str) -> Path:
    path = DATA_ROOT.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not present at {path} (set MGCN_DATA_ROOT to run this test)")
    return path


@pytest.fixture
def data_root() -> Path:
    return require_data()
