"""model.transfer: a Human3.6M network's weights start a CMU one, joint by joint."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model.mgcn import MGCN
from model.presets import make_config
from model.skeleton import CMU, H36M
from model.transfer import component_map, joint_map, transfer_weights


def network(skeleton: str, seed: int, **overrides) -> MGCN:
    torch.manual_seed(seed)
    return MGCN(make_config("small", skeleton=skeleton, horizon=10, **overrides)).eval()


def trained_like(model: MGCN) -> MGCN:
    """Batch-norm statistics away from their defaults, so that copying them shows."""
    with torch.no_grad():
        for name, buffer in model.named_buffers():
            if name.endswith(("running_mean", "running_var")):
                buffer.copy_(torch.rand_like(buffer) + 0.5)
    return model


def test_a_network_transferred_to_its_own_skeleton_is_the_same_network():
    source, target = trained_like(network("h36m", 1)), network("h36m", 2)
    observed = torch.randn(4, 10, 66) * 100
    assert not torch.allclose(source(observed), target(observed))
    assert transfer_weights(source, target) == 1.0
    torch.testing.assert_close(target(observed), source(observed), rtol=0, atol=0)


def test_the_skeletons_share_joints_by_name_and_components_by_their_joints():
    joints = joint_map(H36M, CMU)
    cmu_names, h36m_names = CMU.used_names(), H36M.used_names()
    unmatched = [cmu_names[i] for i in np.nonzero(joints < 0)[0]]
    assert unmatched == ["spine", "upper_neck", "left_fingers", "right_fingers"]
    assert all(h36m_names[j] == cmu_names[i] for i, j in enumerate(joints) if j >= 0)
    # CMU lists the left leg first, Human3.6M the right one: the legs' components swap, the rest stay
    assert component_map(H36M.components_s2, CMU.components_s2, joints).tolist() == [2, 3, 0, 1, 4, 5, 6, 7, 8, 9]
    assert component_map(H36M.components_s3, CMU.components_s3, joints).tolist() == [1, 0, 2, 3, 4]


def test_shared_joints_carry_their_weights_to_cmu_and_the_others_keep_their_start():
    source, target = trained_like(network("h36m", 1)), network("cmu", 2)
    fresh = {name: value.clone() for name, value in target.state_dict().items()}
    shared = transfer_weights(source, target)
    assert 0.85 < shared < 1.0
    after, before = target.state_dict(), source.state_dict()
    cmu, h36m = CMU.used_names(), H36M.used_names()

    def node(names: list[str], joint: str, axis: int) -> int:
        return 3 * names.index(joint) + axis

    knee, wrist = (node(cmu, "left_knee", 0), node(h36m, "left_knee", 0)), (node(cmu, "right_wrist", 1),
                                                                           node(h36m, "right_wrist", 1))
    adjacency = "sim.0.gcn.s1.0.layers.0.conv.adjacency"
    assert after[adjacency][knee[0], wrist[0]] == before[adjacency][knee[1], wrist[1]]
    spine = node(cmu, "spine", 2)
    torch.testing.assert_close(after[adjacency][spine], fresh[adjacency][spine])  # no Human3.6M joint: as it began
    features = target.config.feature_dim
    norm = "encode.s1.norm.running_mean"
    assert torch.equal(after[norm].view(-1, features)[knee[0]], before[norm].view(-1, features)[knee[1]])
    for name in ("sim.0.gcn.s1.0.layers.0.conv.weight", "sim.0.cross.s2_to_s1.target_embedding.0.weight",
                 "decoder.to_dct.weight"):
        assert torch.equal(after[name], before[name])  # no node axis: whole
    # the CMU left leg's s2 component (0) is Human3.6M's left leg (2): its STM block and its component nodes
    hidden = target.config.stm_hidden
    assert torch.equal(after["stm.down.s2.w_in"][:hidden, knee[0]], before["stm.down.s2.w_in"][2 * hidden:3 * hidden,
                                                                                                   knee[1]])
    assert torch.equal(after["stm.down.s2.w_in"] * (1 - target.stm.down.s2.mask_in), torch.zeros_like(fresh[
        "stm.down.s2.w_in"]))  # nothing outside CMU's own components
    s2 = "sim.0.gcn.s2.0.layers.0.conv.adjacency"
    assert torch.equal(after[s2][0:3, 0:3], before[s2][6:9, 6:9])
    observed = torch.randn(2, 10, 75) * 100
    assert torch.isfinite(target(observed)).all()


def test_angle_networks_and_other_sizes_are_refused():
    with pytest.raises(ValueError, match="joint positions only"):
        transfer_weights(network("h36m", 1, representation="expmap"), network("h36m", 2, representation="expmap"))
    wider = dataclasses.replace(network("h36m", 1).config, skeleton="cmu", feature_dim=96)
    with pytest.raises(ValueError, match="more than their skeleton"):
        transfer_weights(network("h36m", 1), MGCN(wider))


@pytest.mark.slow
def test_mgcn_train_starts_a_cmu_run_from_a_human36m_checkpoint(data_root, tmp_path, capsys):
    from model.checkpoint import load_checkpoint
    from model.train import main as mgcn_train

    common = ["--preset", "small", "--horizon", "10", "--actions", "walking", "--batch-size", "64", "--stride", "10",
              "--threads", "1", "--epochs", "1"]
    mgcn_train(["--dataset", "h36m", *common, "--max-minutes", "0.2", "--out", str(tmp_path / "h36m")])
    source = tmp_path / "h36m" / "best.pt"
    capsys.readouterr()
    # learning rate 0: the weights stay where the transfer put them
    mgcn_train(["--dataset", "cmu", *common, "--init", str(source), "--lr", "0", "--out", str(tmp_path / "cmu")])
    assert "of the weights, by shared joint" in capsys.readouterr().out
    tuned, _ = load_checkpoint(tmp_path / "cmu" / "best.pt")
    original, _ = load_checkpoint(source)
    assert tuned.config.skeleton == "cmu" and tuned.config.feature_dim == original.config.feature_dim
    name = "sim.0.cross.s2_to_s1.target_embedding.0.weight"
    assert torch.equal(tuned.state_dict()[name], original.state_dict()[name])
