"""Ensembles as one network: the mean forecast of several trained networks, exported as one graph."""

from __future__ import annotations

import torch
from torch import nn


class EnsembleAveraged(nn.Module):
    """The mean of the members' forecasts, for networks that see the same poses and forecast the same frames.

    Why: two networks trained apart make partly independent errors, and their mean beat either member at every
    horizon; each shipped ensemble is better than its horizon's default at every horizon (docs/accuracy.md). It
    costs one forward pass per member, so it is a named model, never a default (the registry ranks models by
    passes).
    """

    def __init__(self, networks: list[nn.Module]) -> None:
        super().__init__()
        if len(networks) < 2:
            raise ValueError("an ensemble needs at least two networks")
        first = networks[0].config
        for network in networks[1:]:
            other = network.config
            for field in ("skeleton", "representation", "input_frames", "horizon"):
                if getattr(other, field) != getattr(first, field):
                    raise ValueError(f"ensemble members differ in {field}: "
                                     f"{getattr(first, field)!r} and {getattr(other, field)!r}")
        self.networks = nn.ModuleList(networks)
        self.config = first  # what export reads (frames, nodes, representation); the members share it

    def forward(self, poses: torch.Tensor) -> torch.Tensor:
        return torch.stack([network(poses) for network in self.networks]).mean(0)
