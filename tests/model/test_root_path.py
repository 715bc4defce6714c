"""The root-path model: untrained it is constant velocity; trained end to end on real data it exports a model
the service loads, and its card scores it beside constant velocity."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from model.root_path import HORIZON, RootPathNet, export, path_error
from service.core.frames import absolute_path, constant_velocity_path, relative_path
from service.core.onnx_options import open_model
from service.core.root_path import RootPathModel
from tests.conftest import require_data


def walking_motion(n: int, frames: int, seed: int = 0) -> np.ndarray:
    """(n, frames, 4) root paths that speed up and turn: xyz mm and heading rad."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi, (n, 1)) + np.cumsum(rng.normal(0, 0.1, (n, frames)), axis=1)
    speed = rng.uniform(5, 60, (n, 1)) + np.cumsum(rng.normal(0, 2, (n, frames)), axis=1)
    steps = np.stack([np.sin(heading) * speed, rng.normal(0, 2, (n, frames)), np.cos(heading) * speed], -1)
    return np.concatenate([rng.normal(0, 3000, (n, 1, 3)) + np.cumsum(steps, axis=1), heading[..., None]], -1)


def test_relative_paths_come_back_to_the_world():
    motion = walking_motion(16, 35)
    relative = relative_path(motion, 9)
    np.testing.assert_allclose(relative[:, 9], 0.0, atol=1e-9)  # the reference frame is the origin
    back = absolute_path(relative[:, 10:], motion[:, 9])
    np.testing.assert_allclose(back[..., :3], motion[:, 10:, :3], atol=1e-6)
    np.testing.assert_allclose(np.angle(np.exp(1j * (back[..., 3] - motion[:, 10:, 3]))), 0.0, atol=1e-9)


def test_an_untrained_root_path_model_is_constant_velocity(tmp_path):
    network = RootPathNet(66)
    path = tmp_path / "fresh-root-path.onnx"
    export(network, path, {"name": "fresh-root-path", "format": "mgcn-root-path/1", "kind": "root_path",
                           "skeleton": "h36m", "joints": 22, "input_frames": 10, "horizon": HORIZON})
    model = RootPathModel(path, *open_model(path))
    motion = walking_motion(8, 10, seed=1)
    windows = np.random.default_rng(2).normal(0, 300, (8, 10, 66)).astype(np.float32)
    placed = model.world_paths(windows, motion, HORIZON)
    expected = constant_velocity_path(motion, HORIZON)
    np.testing.assert_allclose(placed[..., :3], expected[..., :3], atol=0.05)  # float32 graph, metres of path
    np.testing.assert_allclose(np.angle(np.exp(1j * (placed[..., 3] - expected[..., 3]))), 0.0, atol=1e-5)


def test_the_path_error_weighs_a_turn_by_how_far_it_moves_the_joints():
    body = torch.zeros(1, 1, 2, 3)
    body[0, 0, 1] = torch.tensor([1000.0, 0.0, 0.0])  # the root (placed at 0) and a joint 1 m to its side
    truth = torch.zeros(1, 1, 4)
    turned = torch.tensor([[[0.0, 0.0, 0.0, 0.1]]])  # 0.1 rad: the joint moves 2 sin(0.05) m, the root not at all
    expected = 2000.0 * np.sin(0.05) / 3  # the mean over the root, the fixed joint and the moved one
    assert float(path_error(turned, truth, body)) == pytest.approx(expected, rel=1e-5)


@pytest.mark.slow
def test_mgcn_root_path_trains_exports_and_scores_on_real_data(tmp_path, data_root):
    from model.root_path import main

    require_data("h36m", "S11")
    main(["--epochs", "1", "--stride", "400", "--train-folders", "S1", "--out", str(tmp_path),
          "--data-root", str(data_root)])
    card = json.loads((tmp_path / "h36m-root-path.json").read_text())
    assert card["kind"] == "root_path" and card["training"]["folders"] == ["S1"]
    assert card["validation"]["held_out"] is True
    for protocol in ("srnn8", "256"):
        scores = card["validation"][protocol]
        assert set(scores) == {"constant_velocity", "root_path"}
        assert 0 < scores["constant_velocity"]["80"] < scores["constant_velocity"]["1000"]
    path = tmp_path / "h36m-root-path.onnx"
    assert RootPathModel(path, *open_model(path)).horizon == HORIZON
