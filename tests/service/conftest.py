"""Service fixtures: the shipped models, through the real app and its lifespan."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.registry import ModelRegistry
from service.settings import BUNDLED_MODELS, Settings


@pytest.fixture(scope="session")
def models_dir():
    assert list(BUNDLED_MODELS.glob("*.onnx")), "the bundled models are missing from service/models"
    return BUNDLED_MODELS


def make_settings(**overrides) -> Settings:
    return Settings(**{"threads": 1, **overrides})


@pytest.fixture(scope="session")
def registry(models_dir) -> ModelRegistry:
    return ModelRegistry.load(make_settings(models_dir=models_dir))


@pytest.fixture
def client(models_dir):
    with TestClient(create_app(make_settings(models_dir=models_dir))) as test_client:
        yield test_client


def walking_poses(frames: int = 10, joints: int = 22, seed: int = 0) -> np.ndarray:
    """A plausible moving pose sequence (mm): a fixed pose plus a smooth per-joint drift."""
    rng = np.random.default_rng(seed)
    base = rng.normal(scale=300, size=(1, joints, 3))
    drift = rng.normal(scale=8, size=(1, joints, 3))
    return base + drift * np.arange(frames)[:, None, None]
