"""Data-parallel training: two real processes over gloo take the step that one process takes on the whole batch."""

from __future__ import annotations

import pytest
import torch

from model import build_model
from model.parallel import Replica, run_replicated
from model.training import motion_loss


def _windows() -> torch.Tensor:
    generator = torch.Generator().manual_seed(3)
    return torch.randn(8, 20, 66, generator=generator).cumsum(1) * 10 + 200


def _share_gradients(windows: torch.Tensor, replica: Replica) -> tuple[float, list[torch.Tensor], int]:
    torch.manual_seed(0)
    model = build_model("small", horizon=10).eval()  # no dropout, fixed batch-norm statistics: shares add up exactly
    share = replica.share(windows)
    loss = motion_loss(model.forward_sequence(share[:, :10]), share)
    loss.backward()
    parameters = list(model.parameters())
    mean_loss = replica.average(parameters, loss)
    return float(mean_loss), [p.grad.clone() for p in parameters], len(share)


@pytest.mark.slow
def test_two_processes_average_their_shares_into_the_whole_batch_gradient():
    windows = _windows()
    whole_loss, whole, whole_size = run_replicated(_share_gradients, 1, windows)
    mean_loss, averaged, share_size = run_replicated(_share_gradients, 2, windows)
    assert (whole_size, share_size) == (8, 4)
    assert mean_loss == pytest.approx(whole_loss, rel=1e-5)
    assert all(torch.allclose(a, w, rtol=1e-4, atol=1e-7) for a, w in zip(averaged, whole))
    assert any(g.abs().sum() > 0 for g in averaged)
    # the leader's own share alone is not the whole batch's gradient: the average did the work
    own_loss, own, _ = _share_gradients(windows[:4], Replica())
    assert not all(torch.allclose(o, w, rtol=1e-4, atol=1e-7) for o, w in zip(own, whole))


def test_a_stop_vote_reaches_every_process_and_shares_must_be_equal():
    assert run_replicated(_votes, 2) == [True, True]
    with pytest.raises(ValueError, match="does not split evenly"):
        Replica(0, 2).share(torch.zeros(3, 1))


def _votes(replica: Replica) -> list[bool]:
    return replica.gather(replica.any(replica.rank == 1))  # only the follower asks to stop


def _fails_on_the_follower(replica: Replica) -> None:
    if not replica.leader:
        raise ValueError("the follower's own failure")
    replica.any(False)  # the leader waits in a collective that the follower never joins


@pytest.mark.slow
def test_a_follower_failing_alone_makes_the_leader_raise_its_report():
    with pytest.raises(RuntimeError, match="the follower's own failure"):
        run_replicated(_fails_on_the_follower, 2)
