"""Ensembles of trained models: each future frame is the mean of the models that forecast it, at evaluation
and as one exported graph."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import onnxruntime
import pytest
import torch

from model.checkpoint import load_checkpoint
from model.ensemble import EnsembleAveraged
from model.evaluate import ensemble_predictor, load_predictor
from model.export import export_onnx, forward_passes, parity_error
from model.export import main as mgcn_export
from model.mirror import MirrorAveraged
from model.train import main as mgcn_train
from tests.conftest import fresh_network, walking_poses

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


def two_networks(horizon: int = 10):
    """A fresh network and a copy with every weight moved by about 5%: two members whose forecasts differ."""
    first = fresh_network(horizon)
    second = copy.deepcopy(first)
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for parameter in second.parameters():
            parameter.mul_(1 + 0.05 * torch.randn(parameter.shape, generator=generator))
    return first, second


def test_an_ensemble_network_forecasts_its_members_mean_and_exports_as_one_graph(tmp_path):
    first, second = two_networks()
    ensemble = EnsembleAveraged([first, second])
    observed = torch.from_numpy(np.stack([walking_poses(10, seed=s).reshape(10, -1) for s in range(4)])).float()
    with torch.no_grad():
        a, b, mean = first(observed), second(observed), ensemble(observed)
    assert (a - b).abs().max() > 0.1  # mm: the members differ, so their mean is neither
    torch.testing.assert_close(mean, (a + b) / 2)
    path = tmp_path / "ensemble.onnx"
    export_onnx(ensemble, path)
    assert parity_error(ensemble, path, observed.numpy()) <= 0.01
    assert forward_passes(first) == 1 and forward_passes(ensemble) == 2
    assert forward_passes(MirrorAveraged(ensemble)) == 4


def test_ensemble_members_must_see_and_forecast_the_same_frames():
    with pytest.raises(ValueError, match="horizon"):
        EnsembleAveraged([fresh_network(10), fresh_network(25)])
    with pytest.raises(ValueError, match="representation"):
        EnsembleAveraged([fresh_network(10), fresh_network(10, "expmap")])
    with pytest.raises(ValueError, match="at least two"):
        EnsembleAveraged([fresh_network(10)])


@pytest.mark.slow
def test_mgcn_export_with_a_second_checkpoint_writes_the_ensemble_and_its_card(synthetic_root, tmp_path):
    common = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--actions", "walking", "--batch-size", "64",
              "--stride", "10", "--threads", "1", "--epochs", "1", "--data-root", str(synthetic_root)]
    runs = [tmp_path / f"seed{seed}" for seed in (0, 1)]
    for seed, out in enumerate(runs):
        mgcn_train(common + ["--seed", str(seed), "--out", str(out)])
    first, second = (run / "best.pt" for run in runs)
    mgcn_export([str(first), "--with", str(second), "--name", "h36m-pair-t10", "--out", str(tmp_path / "models"),
                 "--data-root", str(synthetic_root)])
    card = json.loads((tmp_path / "models" / "h36m-pair-t10.json").read_text())
    assert card["passes"] == 2 and not card["mirror_average"]
    assert [m["checkpoint"] for m in card["ensemble"]] == [str(first), str(second)]
    session = onnxruntime.InferenceSession(str(tmp_path / "models" / "h36m-pair-t10.onnx"),
                                           providers=["CPUExecutionProvider"])
    observed = np.stack([walking_poses(10, seed=s).reshape(10, -1) for s in range(3)]).astype(np.float32)
    with torch.no_grad():
        members = [load_checkpoint(p)[0](torch.from_numpy(observed)).numpy() for p in (first, second)]
    np.testing.assert_allclose(session.run(None, {"poses": observed})[0], (members[0] + members[1]) / 2, atol=0.01)
