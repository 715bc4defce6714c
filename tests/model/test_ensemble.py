"""Ensembles of trained models: each future frame is the mean of the models that forecast it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.evaluate import ensemble_predictor, load_predictor
from tests.conftest import walking_poses

MODELS = Path(__file__).resolve().parents[2] / "service" / "models"


def test_a_short_model_joins_a_long_one_over_its_own_frames_only():
    short, long = MODELS / "h36m-small-t10.onnx", MODELS / "h36m-small-t25.onnx"
    observed = np.stack([walking_poses(10, seed=s).reshape(10, -1) for s in range(3)]).astype(np.float32)
    mean, horizon = ensemble_predictor([short, long])
    forecast = mean(observed)
    ten, twenty_five = (load_predictor(p)[0](observed) for p in (short, long))
    assert horizon == 25 and forecast.shape == twenty_five.shape
    np.testing.assert_allclose(forecast[:, :10], (ten + twenty_five[:, :10]) / 2, atol=1e-4)
    np.testing.assert_allclose(forecast[:, 10:], twenty_five[:, 10:], atol=1e-4)
    assert ensemble_predictor([short, long], horizon=10)[1] == 10
    with pytest.raises(ValueError, match="fewer than 25"):
        ensemble_predictor([short], horizon=25)
