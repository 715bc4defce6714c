"""The network's behaviour: shapes, the paper's structure (STM, SIM, decoder) and its ablations."""

import math

import pytest
import torch

from model import build_model
from model.info import cost
from model.mgcn import CROSS_SCALE_WEIGHTS, MGCN, SCALES, ComponentMLP, node_layout
from model.presets import make_config
from model.skeleton import get_angle_nodes, get_skeleton

ABLATIONS = [{"stm": "mean"}, {"cross_scale": False}, {"decoder": "parallel"}]


def observed_poses(batch: int, skeleton: str = "h36m", seed: int = 0) -> torch.Tensor:
    nodes = 3 * get_skeleton(skeleton).num_used
    generator = torch.Generator().manual_seed(seed)
    base = torch.randn(batch, 1, nodes, generator=generator) * 300
    drift = torch.randn(batch, 1, nodes, generator=generator) * 5
    return base + drift * torch.arange(10.0)[None, :, None]


def trained_like(network: torch.nn.Module, seed: int = 1) -> torch.nn.Module:
    """Scales the output layer up from its near-zero start, so every path visibly reaches the output."""
    torch.manual_seed(seed)
    with torch.no_grad():
        network.decoder.to_dct.weight.normal_(0, 0.1)
    return network.eval()


@pytest.mark.parametrize("skeleton", ["h36m", "cmu"])
@pytest.mark.parametrize("horizon", [10, 25])
def test_output_shapes(skeleton, horizon):
    network = build_model("small", skeleton=skeleton, horizon=horizon).eval()
    x = observed_poses(3, skeleton)
    assert network(x).shape == (3, horizon, x.shape[2])
    assert network.forward_sequence(x).shape == (3, 10 + horizon, x.shape[2])


def test_paper_preset_structure_and_cost():
    network = build_model("paper", horizon=25).eval()
    assert network(observed_poses(2)).shape == (2, 25, 66)
    assert len(network.sim) == 3 and all(len(stack.gcn[s]) == 6 for stack in network.sim for s in SCALES)
    paper, small = cost("paper", 10), cost("small", 10)
    assert paper["flops"] / small["flops"] >= 20


def test_cross_scale_blocks_join_adjacent_scales_only():
    network = build_model("small")
    for stack in network.sim:
        assert sorted(stack.cross) == ["s1_to_s2", "s2_to_s1", "s2_to_s3", "s3_to_s2"]
    assert CROSS_SCALE_WEIGHTS == {("s2", "s1"): 1.0, ("s1", "s2"): 0.5, ("s3", "s2"): 0.5, ("s2", "s3"): 1.0}


def test_untrained_network_starts_near_zero_velocity():
    network = build_model("small").eval()
    x = observed_poses(4)
    with torch.no_grad():
        error = (network(x) - x[:, -1:]).abs().max()
    assert error < 50.0  # mm: the global residual dominates before training


def test_stm_components_see_only_their_own_joints():
    """Perturbing one component's joints changes that component's aggregate and nothing else."""
    skeleton = get_skeleton("h36m")
    network = build_model("small").eval()
    for scale, components in (("s2", skeleton.components_s2), ("s3", skeleton.components_s3)):
        down = network.stm.down[scale]
        assert isinstance(down, ComponentMLP)
        x = torch.randn(2, 66, 20)
        for c, members in enumerate(components):
            nudged = x.clone()
            nudged[:, [3 * j + a for j in members for a in range(3)]] += 1.0
            changed = (down(nudged) - down(x)).abs().amax(dim=(0, 2)) > 1e-6
            assert changed.nonzero().flatten().tolist() == [3 * c, 3 * c + 1, 3 * c + 2], (scale, c)
        up = network.stm.up[scale]
        h = torch.randn(2, 3 * len(components), 20)
        for c, members in enumerate(components):
            nudged = h.clone()
            nudged[:, 3 * c:3 * c + 3] += 1.0
            changed = (up(nudged) - up(h)).abs().amax(dim=(0, 2)) > 1e-6
            assert changed.nonzero().flatten().tolist() == sorted(3 * j + a for j in members for a in range(3))


def test_cross_scale_attention_is_a_softmax_over_source_nodes():
    block = build_model("small").sim[0].cross["s2_to_s1"]
    target, source = torch.randn(3, 66, 64), torch.randn(3, 30, 64)
    attention = block.attention(target, source)
    assert attention.shape == (3, 66, 30)
    torch.testing.assert_close(attention.sum(dim=-1), torch.ones(3, 66))
    assert not torch.allclose(attention.sum(dim=1), torch.full((3, 30), 66 / 30))
    torch.testing.assert_close(block(target, source), attention @ source)


@pytest.mark.parametrize("overrides", [{}, *ABLATIONS], ids=["full", "mean-stm", "no-cs-b", "parallel"])
@pytest.mark.parametrize("scale", SCALES)
def test_every_scale_contributes_to_the_output(overrides, scale):
    """Zeroing one scale's encoded features changes the prediction, in the full model and every ablation."""
    network = trained_like(build_model("small", **overrides))
    x = observed_poses(4)
    with torch.no_grad():
        reference = network(x)
        handle = network.encode[scale].register_forward_hook(lambda module, inputs, output: torch.zeros_like(output))
        silenced = network(x)
        handle.remove()
    assert (reference - silenced).abs().max() > 1e-2, scale


@pytest.mark.parametrize("overrides", ABLATIONS, ids=["mean-stm", "no-cs-b", "parallel"])
def test_every_ablation_changes_the_forward_pass(overrides):
    """With every shared parameter equal to the full model's, the ablated forward still differs."""
    full = trained_like(build_model("small"))
    ablated = build_model("small", **overrides)
    missing, _ = ablated.load_state_dict(full.state_dict(), strict=False)
    assert set(missing) <= {name for name, _ in ablated.named_buffers()}  # it adds no parameter of its own
    ablated.eval()
    x = observed_poses(4)
    with torch.no_grad():
        assert (full(x) - ablated(x)).abs().max() > 1e-2


def test_parallel_decoder_has_the_same_parameters_as_coarse_to_fine():
    full, parallel = build_model("small"), build_model("small", decoder="parallel")
    assert [(n, p.shape) for n, p in full.named_parameters()] == [(n, p.shape) for n, p in parallel.named_parameters()]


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


def test_dropout_makes_training_mode_stochastic_and_eval_mode_not():
    network = build_model("small")
    x = observed_poses(5)
    with torch.no_grad():
        assert not torch.equal(network.train()(x), network(x))
        network.eval()
        assert torch.equal(network(x), network(x))


@pytest.mark.parametrize("overrides", [{}, *ABLATIONS], ids=["full", "mean-stm", "no-cs-b", "parallel"])
def test_gradients_reach_every_parameter(overrides):
    """In float64, where a gradient that is zero in exact arithmetic (a bias that batch norm or a softmax
    cancels) comes out about 1e-21 of the largest one and the smallest real one about 1e-7."""
    network = build_model("small", **overrides).double()
    loss = network.forward_sequence(observed_poses(8).double()).square().mean()
    loss.backward()
    largest = max(parameter.grad.abs().max() for parameter in network.parameters())
    for name, parameter in network.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().max() > 1e-12 * largest, name


def test_dct_inside_the_network_is_the_orthonormal_dct_ii():
    """Against the defining sum: X_k = s_k sum_n x_n cos(pi (2n + 1) k / 2N), s_0 = sqrt(1/N), s_k = sqrt(2/N)."""
    network = build_model("small", horizon=25)
    frames = 35
    signal = torch.randn(frames, dtype=torch.float64)
    expected = torch.tensor([
        (math.sqrt(1 / frames) if k == 0 else math.sqrt(2 / frames))
        * sum(float(signal[n]) * math.cos(math.pi * (2 * n + 1) * k / (2 * frames)) for n in range(frames))
        for k in range(frames)
    ], dtype=torch.float64)
    torch.testing.assert_close(network.dct.double() @ signal, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(network.idct.double() @ expected, signal, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("skeleton", ["h36m", "cmu"])
def test_angle_nodes_partition_into_components_that_rotate_whole_joints(skeleton):
    angles = get_angle_nodes(skeleton)
    layout = node_layout(get_skeleton(skeleton), "expmap")
    assert layout.nodes == len(angles.dims) == len(set(angles.dims)) and layout.unit == 1.0
    assert {(d - 3) // 3 for d in angles.dims} == set(angles.joints)  # every joint has a moving dim
    for scale in ("s2", "s3"):
        nodes = sorted(n for group in layout.components[scale] for n in group)
        assert nodes == list(range(layout.nodes)), scale  # the components cover each node exactly once
    model = MGCN(make_config("small", skeleton=skeleton, representation="expmap")).eval()
    assert model(torch.zeros(2, 10, layout.nodes)).shape == (2, 10, layout.nodes)


def test_the_mean_ablation_averages_each_axis_of_a_component_for_angles_too():
    layout = node_layout(get_skeleton("h36m"), "expmap")
    model = MGCN(make_config("small", representation="expmap", stm="mean"))
    down = model.stm.down["s2"].matrix
    for component, nodes in enumerate(layout.components["s2"]):
        for axis in range(3):
            row = down[3 * component + axis]
            same_axis = [n for n in nodes if layout.axes[n] == axis]
            assert set(row.nonzero().flatten().tolist()) == set(same_axis)  # only its own joints, this axis
            assert (not same_axis) or torch.isclose(row.sum(), torch.tensor(1.0))
