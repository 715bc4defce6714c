"""The training step's parts: loss, augmentation, precision choice, and one real step."""

import pytest
import torch

from model import build_model
from model.data import get_dataset, load_sequences
from model.skeleton import get_skeleton
from model.training import (
    Augmenter,
    Recipe,
    WeightAverage,
    angle_loss,
    frame_weights,
    make_optimizer,
    make_train_step,
    motion_loss,
    mpjpe,
    resolve_precision,
)
from tests.conftest import require_data


def windows(batch: int = 4, frames: int = 20, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randn(batch, frames, 66, generator=generator).cumsum(1) * 10


def test_mpjpe_is_the_mean_euclidean_joint_error():
    target = torch.zeros(1, 2, 6)
    predicted = target.clone()
    predicted[0, 0, :3] = torch.tensor([3.0, 4.0, 0.0])  # one joint of one frame 5 mm off
    assert mpjpe(predicted, target).item() == pytest.approx(5 / 4)


def test_velocity_term_sees_what_position_error_does_not():
    target = windows()
    shifted = target + 7.0  # a constant offset: positions off, velocities exact
    assert motion_loss(shifted, target, 1.0).item() == pytest.approx(motion_loss(shifted, target).item(), rel=1e-5)
    jitter = target + torch.randn_like(target)
    assert motion_loss(jitter, target, 1.0) > motion_loss(jitter, target) * 1.5


def test_observed_weight_zero_scores_the_future_frames_only():
    target = windows(frames=20)
    wrong_past, wrong_future = target.clone(), target.clone()
    wrong_past[:, :10] += torch.randn_like(target[:, :10])
    wrong_future[:, 10:] += torch.randn_like(target[:, 10:])
    future_only = frame_weights(10, 10, 0.0)
    assert frame_weights(10, 10, 1.0) is None  # the paper's plain mean
    for loss in (motion_loss, angle_loss):
        assert loss(wrong_future, target, 1.0, future_only) > 0
        # the first future frame's velocity comes from the last observed frame, which still counts there
        past_but_last = target.clone()
        past_but_last[:, :9] += 5.0
        assert loss(past_but_last, target, 1.0, future_only).item() == pytest.approx(0.0, abs=1e-5)
        assert loss(wrong_past, target, 1.0, future_only).item() > 0  # frame 9 moved, so the velocity into 10 is off
        assert loss(wrong_past, target, 0.0, future_only).item() == pytest.approx(0.0, abs=1e-5)


def test_frame_weights_at_one_give_the_plain_mean_and_half_weight_interpolates():
    target = windows(frames=20)
    predicted = target + torch.randn_like(target)
    equal = torch.ones(20)
    unweighted = motion_loss(predicted, target, 1.0).item()
    assert motion_loss(predicted, target, 1.0, equal).item() == pytest.approx(unweighted, rel=1e-5)
    past, future = mpjpe(predicted[:, :10], target[:, :10]), mpjpe(predicted[:, 10:], target[:, 10:])
    half = mpjpe(predicted, target, frame_weights(10, 10, 0.5))
    assert half.item() == pytest.approx(((0.5 * 10 * past + 10 * future) / 15).item(), rel=1e-5)


def test_mirroring_a_real_pose_keeps_bone_lengths_and_twice_is_identity():
    require_data("h36m", "S1")
    spec = get_dataset("h36m")
    sequence = load_sequences(spec, ["S1"], actions=["walking"])[0]
    used = list(spec.skeleton.used_joints)
    batch = torch.from_numpy(sequence.frames[:20, used].reshape(1, 20, -1).copy()).repeat(2, 1, 1)
    augment = Augmenter(spec.skeleton, Recipe(mirror_probability=1.0))
    generator = torch.Generator().manual_seed(0)
    mirrored = augment(batch, generator)
    torch.testing.assert_close(augment(mirrored, generator), batch)
    joints, flipped = batch.unflatten(-1, (-1, 3)), mirrored.unflatten(-1, (-1, 3))
    names = get_skeleton("h36m").used_names()
    left, right = names.index("left_wrist"), names.index("right_wrist")
    torch.testing.assert_close(flipped[..., left, 0], -joints[..., right, 0])
    torch.testing.assert_close(flipped[..., left, 1:], joints[..., right, 1:])
    # the lateral spread of the pose is preserved: distances between joints do not change
    torch.testing.assert_close(torch.cdist(flipped[0], flipped[0]).flatten(1).sort(-1).values,
                               torch.cdist(joints[0], joints[0]).flatten(1).sort(-1).values, atol=1e-2, rtol=1e-4)


def test_reversal_plays_windows_backwards_and_probability_zero_changes_nothing():
    batch = windows()
    generator = torch.Generator().manual_seed(0)
    reversed_batch = Augmenter(get_skeleton("h36m"), Recipe(reverse_probability=1.0))(batch, generator)
    torch.testing.assert_close(reversed_batch, batch.flip(1))
    assert Augmenter(get_skeleton("h36m"), Recipe())(batch, generator) is batch


def test_auto_precision_follows_the_cpu_bf16_unit():
    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu, flags={"avx2", "fma"}) == "fp32"
    assert resolve_precision("fp32", cpu, flags={"amx_bf16"}) == "fp32"
    assert resolve_precision("bf16", cpu, flags=set()) == "bf16"
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("fp8", cpu)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_training_step_moves_the_weights_and_bf16_keeps_the_output_float32(precision):
    torch.manual_seed(0)
    network = build_model("small")
    before = [p.detach().clone() for p in network.parameters()]
    step = make_train_step(network, make_optimizer(network, 1e-3), Recipe(velocity_weight=0.5), precision)
    loss = step(windows(8))
    assert torch.isfinite(loss) and loss.dtype == torch.float32
    assert all(not torch.equal(b, p) for b, p in zip(before, network.parameters()))
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
        assert network.eval()(windows(2)[:, :10]).dtype == torch.float32


@pytest.mark.slow
def test_weight_average_tracks_parameters_and_batch_norm_statistics_from_the_start():
    torch.manual_seed(0)
    network = build_model("small").train()
    average = WeightAverage(network, decay=0.999)
    with torch.no_grad():
        for _ in range(30):  # batch norm learns a running variance far below its initial 1
            network(windows(16)[:, :10] * 0.01)
    target = network.encode["s1"].norm.running_var.mean().item()
    assert target < 0.1
    for _ in range(200):
        average.update(network)
    assert average.module.encode["s1"].norm.running_var.mean().item() == pytest.approx(target, rel=0.05)
    with torch.no_grad():
        network.decoder.to_dct.weight.add_(1.0)
    average.update(network)
    shift = (average.module.decoder.to_dct.weight - network.decoder.to_dct.weight + 1.0).mean().item()
    # update 201 moves the average by 1 - decay of the change, with the decay still warming up: 1 - 202/211
    assert shift == pytest.approx(9 / 211, rel=1e-3)


def test_a_teacher_adds_its_weighted_loss_on_the_future_frames_only():
    torch.manual_seed(0)
    network = build_model("small").eval()  # no dropout: the same forward every time
    batch, seen = windows(4), []
    optimizer = make_optimizer(network, 0.0)
    forecast = batch[:, 10:] + 3.0

    def teacher(observed: torch.Tensor) -> torch.Tensor:
        seen.append(observed.shape)
        return forecast

    plain = make_train_step(network, optimizer, Recipe())(batch)
    taught = make_train_step(network, optimizer, Recipe(teacher_weight=0.5), teacher=teacher)(batch)
    with torch.no_grad():
        predicted = network.forward_sequence(batch[:, :10])
    assert seen == [torch.Size([4, 10, 66])]
    assert taught.item() == pytest.approx(plain.item() + 0.5 * mpjpe(predicted[:, 10:], forecast).item(), rel=1e-4)
    with pytest.raises(ValueError, match="teacher"):
        make_train_step(network, optimizer, Recipe(teacher_weight=0.5))


def test_weight_decay_shrinks_the_matrices_and_leaves_norms_and_biases_alone():
    network = build_model("small")
    before = {name: p.detach().clone() for name, p in network.named_parameters()}
    optimizer = make_optimizer(network, lr=0.1, weight_decay=0.5)
    for parameter in network.parameters():
        parameter.grad = torch.zeros_like(parameter)  # no gradient: only the decay moves a weight
    optimizer.step()
    for name, parameter in network.named_parameters():
        expected = before[name] * (1 - 0.1 * 0.5) if parameter.ndim >= 2 else before[name]
        torch.testing.assert_close(parameter.detach(), expected, msg=name)
    plain = make_optimizer(network, lr=0.1)
    assert all(group["weight_decay"] == 0 for group in plain.param_groups)
