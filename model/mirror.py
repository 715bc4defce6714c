"""Left/right mirroring of position windows: the training augmentation and the test-time average."""

from __future__ import annotations

import torch
from torch import nn

from model.skeleton import Skeleton, get_skeleton


class Mirror(nn.Module):
    """(batch, frames, J*3) positions -> the mirrored body: x (lateral, see Skeleton.hips) negated and each
    joint swapped with its other-side twin. Mirroring twice is the identity."""

    def __init__(self, skeleton: Skeleton) -> None:
        super().__init__()
        self.register_buffer("swap", torch.tensor(skeleton.mirrored_used()), persistent=False)
        self.register_buffer("flip", torch.tensor([-1.0, 1.0, 1.0]), persistent=False)

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        joints = windows.unflatten(-1, (-1, 3))
        return (joints[..., self.swap, :] * self.flip).flatten(-2)


class MirrorAveraged(nn.Module):
    """Test-time mirroring: the mean of the network's forecast and the mirrored forecast of the mirrored poses.

    Why: the networks train on mirrored windows too, so the two forecasts are estimates of the same future
    whose errors partly cancel (S11: 0.1-0.9 mm less at every horizon for the 25-frame model). Both halves run
    as one batch, so it costs one forward pass of twice the batch.
    """

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        if network.config.representation != "positions":
            raise ValueError("mirroring is defined for position models only")
        self.network = network
        self.config = network.config
        self.mirror = Mirror(get_skeleton(network.config.skeleton))

    def forward(self, poses: torch.Tensor) -> torch.Tensor:
        both = self.network(torch.cat([poses, self.mirror(poses)])).unflatten(0, (2, -1))
        return 0.5 * (both[0] + self.mirror(both[1]))
