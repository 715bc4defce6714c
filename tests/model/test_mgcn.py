import pytest
import torch

from model import build_model
from model.dct import dct_matrix
from model.info import cost
from model.presets import make_config
from model.skeleton import get_skeleton

ABLATIONS = [{"stm": "mean"}, {"cross_scale": False}, {"decoder": "parallel"}]


def observed_poses(batch: int, skeleton: str = "h36m", seed: int = 0) -> torch.Tensor:
    nodes = 3 * get_skeleton(skeleton).num_used
    generator = torch.Generator().manual_seed(seed)
    base = torch.randn(batch, 1, nodes, generator=generator) * 300
    drift = torch.randn(batch, 1, nodes, generator=generator) * 5
    return base + drift * torch.arange(10.0)[None, :, None]


@pytest.mark.parametrize("skeleton", ["h36m", "cmu"])
@pytest.mark.parametrize("horizon", [10, 25])
def test_output_shapes(skeleton, horizon):
    network = build_model("small", skeleton=skeleton, horizon=horizon).eval()
    x = observed_poses(3, skeleton)
    assert network(x).shape == (3, horizon, x.shape[2])
    assert network.forward_sequence(x).shape == (3, 10 + horizon, x.shape[2])


def test_paper_preset_shape_and_cost():
    network = build_model("paper", horizon=25).eval()
    assert network(observed_poses(2)).shape == (2, 25, 66)
    assert len(network.stacks) == 3 and len(network.stacks[0]["s1"]) == 6
    paper, small = cost("paper", 10), cost("small", 10)
    assert paper["flops"] / small["flops"] >= 20


def test_untrained_network_starts_near_zero_velocity():
    network = build_model("small").eval()
    x = observed_poses(4)
    with torch.no_grad():
        error = (network(x) - x[:, -1:]).abs().max()
    assert error < 50.0  # mm: the global residual dominates before training


@pytest.mark.parametrize("overrides", ABLATIONS)
def test_every_ablation_runs_and_differs_in_structure(overrides):
    network = build_model("small", **overrides).eval()
    assert network(observed_poses(2)).shape == (2, 10, 66)
    reference = build_model("small")
    assert sum(p.numel() for p in network.parameters()) != sum(p.numel() for p in reference.parameters())


def test_unknown_preset_or_field_is_an_error():
    with pytest.raises(ValueError, match="unknown preset"):
        make_config("huge")
    with pytest.raises(ValueError, match="unknown config fields"):
        make_config("small", layers=3)
    with pytest.raises(ValueError, match="stm"):
        make_config("small", stm="max")


def test_a_few_steps_on_a_fixed_batch_reduce_the_loss():
    torch.manual_seed(0)
    network = build_model("small")
    sequence = torch.cat([observed_poses(16), observed_poses(16)[:, -1:].repeat(1, 10, 1)], dim=1)
    sequence[:, 10:] += torch.linspace(0, 40, 10)[None, :, None]
    optimizer = torch.optim.Adam(network.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        loss = (network.forward_sequence(sequence[:, :10]) - sequence).unflatten(-1, (-1, 3)).norm(dim=-1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0]


def test_eval_mode_is_deterministic():
    network = build_model("small").eval()
    x = observed_poses(5)
    with torch.no_grad():
        assert torch.equal(network(x), network(x))


def test_gradients_reach_every_parameter():
    network = build_model("small", decoder="parallel")
    loss = network.forward_sequence(observed_poses(8)).square().mean()
    loss.backward()
    for name, parameter in network.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


def test_dct_inside_the_network_matches_numpy():
    network = build_model("small", horizon=25)
    torch.testing.assert_close(network.dct, torch.tensor(dct_matrix(35), dtype=torch.float32))
