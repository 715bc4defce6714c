"""bench/simlpe_retrained.py retrains siMLPe from 10 frames; it is only the exact comparison if its network is
siMLPe's: with the published weights it must forecast what the published graph does. Its 50-frame run spans
sessions, so a resumed run must end where an unbroken one does, and a saved state must score as the peer's own
table does."""

import json

import numpy as np
import onnxruntime
import pytest
import torch

import bench.simlpe_retrained as retrained
from bench.simlpe_retrained import SiMLPe, from_published_graph
from model.batches import TrainingWindows
from model.metrics import HORIZONS_MS
from tests.conftest import DATA_ROOT, require_data

PEER = DATA_ROOT.parent / "peers" / "simlpe" / "simlpe_step.onnx"


def test_the_reimplementation_with_the_published_weights_forecasts_what_the_published_graph_does():
    if not PEER.exists():
        pytest.skip(f"peer model not present at {PEER}")
    network = from_published_graph(PEER)
    assert sum(p.numel() for p in network.parameters()) == 137_580  # the paper's count
    poses = np.random.default_rng(0).normal(scale=0.02, size=(4, 50, 66)).cumsum(axis=1).astype(np.float32)
    published = onnxruntime.InferenceSession(str(PEER), providers=["CPUExecutionProvider"])
    expected = published.run(None, {"motion_in": poses})[0]
    with torch.no_grad():
        forecast = network(torch.from_numpy(poses)).numpy()
    assert np.abs(expected - poses[:, -1:]).max() > 0.01  # the published network moves the poses
    np.testing.assert_allclose(forecast, expected, atol=1e-5)  # metres: 0.01 mm


def test_a_fresh_network_starts_at_zero_velocity_and_refuses_fewer_frames_than_it_forecasts():
    poses = torch.randn(3, 10, 66)
    forecast = SiMLPe(10, 66)(poses)
    torch.testing.assert_close(forecast, poses[:, -1:].expand(-1, 10, -1), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="got 5"):
        SiMLPe(5, 66)


def test_a_run_resumed_from_a_mid_run_checkpoint_ends_where_the_unbroken_run_does(tmp_path, monkeypatch):
    saves, save = [], retrained.save_atomically

    def save_and_keep_a_copy(state: dict, path) -> None:
        saves.append(state["step"])
        save(state, path)
        save(state, tmp_path / f"{state['step']}.pt")

    monkeypatch.setattr(retrained, "CHECKPOINT_EVERY", 2)
    monkeypatch.setattr(retrained, "save_atomically", save_and_keep_a_copy)
    windows = TrainingWindows(rows=torch.randn(300, 96).cumsum(0), starts=torch.arange(280), steps=torch.arange(20))
    unbroken, _ = retrained.train(windows, 10, steps=5, seed=3, checkpoint=tmp_path / "last.pt")
    assert saves == [2, 4, 5]
    (tmp_path / "2.pt").replace(tmp_path / "last.pt")  # as if stopped during step 3
    resumed, _ = retrained.train(windows, 10, steps=5, seed=3, checkpoint=tmp_path / "last.pt")
    assert saves == [2, 4, 5, 4, 5]
    resumed_weights = resumed.state_dict()
    for name, weight in unbroken.state_dict().items():
        torch.testing.assert_close(resumed_weights[name], weight, atol=0, rtol=0, msg=name)
    assert unbroken.spatial_out.weight.abs().max() > 1e-5  # it trained: from 1e-8-scale weights
    with pytest.raises(ValueError, match="holds the run"):
        retrained.train(windows, 10, steps=6, seed=3, checkpoint=tmp_path / "last.pt")


def test_a_checkpoint_holding_the_published_weights_scores_the_published_s11_row(tmp_path):
    """`score --checkpoint` is how a run of hours is judged before it ends: its windows (50 frames before the
    scored future), its 25-frame rollout and its averages must give the peer's own measured table."""
    require_data("h36m", "S11")
    if not PEER.exists():
        pytest.skip(f"peer model not present at {PEER}")
    torch.save({"run": {"observed": 50, "steps": 40_000, "seed": 0}, "step": 40_000,
                "network": from_published_graph(PEER).state_dict()}, tmp_path / "last.pt")
    state, scores = retrained.score_checkpoint(tmp_path / "last.pt")
    assert state["step"] == 40_000
    for protocol in ("srnn8", "256"):
        rows = json.loads((PEER.parent / f"S11_{protocol}.json").read_text())["rows"].values()
        published = [np.mean([row["simlpe32"][str(ms)] for row in rows]) for ms in HORIZONS_MS]
        np.testing.assert_allclose([scores[protocol][str(ms)] for ms in HORIZONS_MS], published, atol=0.02,
                                   err_msg=protocol)
