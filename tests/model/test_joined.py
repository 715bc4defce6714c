"""A joined forecast: the short network's frames first, the long network's after, the offset fading between."""

from __future__ import annotations

import pytest
import torch

from model.joined import BLEND_FRAMES, JoinedForecast
from tests.conftest import fresh_network


def test_the_first_frames_are_the_short_networks_and_the_rest_fade_into_the_long_ones():
    short, long = fresh_network(10), fresh_network(25)
    joined = JoinedForecast(short, long).eval()
    poses = torch.randn(4, 10, 66) * 200
    with torch.no_grad():
        first, whole, answer = short(poses), long(poses), joined(poses)
    assert answer.shape == whole.shape and joined.config.horizon == 25
    torch.testing.assert_close(answer[:, :10], first)
    torch.testing.assert_close(answer[:, 10 + BLEND_FRAMES - 1:], whole[:, 10 + BLEND_FRAMES - 1:])  # faded out
    offset = first[:, 9] - whole[:, 9]
    torch.testing.assert_close(answer[:, 10] - whole[:, 10], offset * (1 - 1 / BLEND_FRAMES), atol=1e-4,
                               rtol=1e-4)  # no jump at the join: the offset fades from where it was


def test_networks_that_do_not_fit_together_are_refused():
    with pytest.raises(ValueError, match="must be the shorter"):
        JoinedForecast(fresh_network(25), fresh_network(10))


def test_a_joined_export_refuses_networks_trained_in_two_frames(tmp_path):
    from model.export import export_checkpoint

    for name, horizon, frame in (("short", 10, "upright"), ("long", 25, "model")):
        network = fresh_network(horizon)
        torch.save({"config": network.config.to_dict(), "dataset": "h36m", "model": network.state_dict(),
                    "args": {"frame": frame}}, tmp_path / f"{name}.pt")
    with pytest.raises(ValueError, match="upright frame"):
        export_checkpoint(tmp_path / "long.pt", tmp_path / "out", first=tmp_path / "short.pt")
    assert not (tmp_path / "out").exists()
