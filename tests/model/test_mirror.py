"""Test-time mirroring: the averaged forecast is exactly mirror-symmetric, and exports as one graph."""

import numpy as np
import onnxruntime
import pytest
import torch

from model.export import export_onnx, parity_error
from model.mirror import Mirror, MirrorAveraged
from model.skeleton import get_skeleton
from tests.conftest import fresh_network


def poses(batch: int = 5, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, 1, 66, generator=generator) * 300
            + torch.randn(batch, 10, 66, generator=generator).cumsum(1) * 5)


def test_the_average_is_mirror_symmetric_where_the_plain_network_is_not():
    network = fresh_network(10)
    averaged, mirror = MirrorAveraged(network), Mirror(get_skeleton("h36m"))
    x = poses()
    with torch.no_grad():
        torch.testing.assert_close(averaged(mirror(x)), mirror(averaged(x)), atol=1e-3, rtol=1e-5)
        assert (network(mirror(x)) - mirror(network(x))).abs().max() > 1.0
        torch.testing.assert_close(averaged(x), 0.5 * (network(x) + mirror(network(mirror(x)))), atol=1e-3, rtol=1e-5)


def test_each_window_is_averaged_with_its_own_mirror_image_in_a_batch():
    network, x = fresh_network(25), poses(7)
    averaged = MirrorAveraged(network)
    with torch.no_grad():
        alone = torch.cat([averaged(x[i:i + 1]) for i in range(len(x))])
        torch.testing.assert_close(averaged(x), alone, atol=1e-3, rtol=1e-5)


def test_the_mirror_average_exports_as_one_graph_with_a_dynamic_batch(tmp_path):
    averaged = MirrorAveraged(fresh_network(10))
    path = tmp_path / "mirrored.onnx"
    export_onnx(averaged, path)
    observed = poses(3).numpy()
    assert parity_error(averaged, path, observed) <= 0.01
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert session.run(None, {"poses": observed[:1]})[0].shape == (1, 10, 66)


def test_angle_models_are_not_mirrored():
    with pytest.raises(ValueError, match="position models"):
        MirrorAveraged(fresh_network(10, "expmap"))


def test_the_cmu_skeleton_mirrors_to_itself_twice():
    mirror = Mirror(get_skeleton("cmu"))
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(2, 10, 75)).astype(np.float32))
    torch.testing.assert_close(mirror(mirror(x)), x)
    assert not torch.allclose(mirror(x), x)

