"""A long forecast whose first frames are a short-horizon network's: the 10-frame network's first 400 ms, then the
25-frame network's frames, joined smoothly, exported as one graph."""

from __future__ import annotations

import torch
from torch import nn

BLEND_FRAMES = 10  # frames over which the short network's last offset fades into the long network's forecast


class JoinedForecast(nn.Module):
    """Why: on S11 the 10-frame network beats the 25-frame one over the first 10 frames by 0.5-2.0 mm, so a
    one-second request gets them; the offset between the two at the short network's last frame decays linearly
    over BLEND_FRAMES more frames, so the answer has no jump. Two passes a window."""

    def __init__(self, short: nn.Module, long: nn.Module, blend_frames: int = BLEND_FRAMES) -> None:
        super().__init__()
        for field in ("skeleton", "representation", "input_frames"):
            if getattr(short.config, field) != getattr(long.config, field):
                raise ValueError(f"joined networks differ in {field}: {getattr(short.config, field)!r} and "
                                 f"{getattr(long.config, field)!r}")
        if short.config.horizon >= long.config.horizon:
            raise ValueError(f"the first network's horizon ({short.config.horizon}) must be the shorter, "
                             f"not {long.config.horizon}")
        self.short, self.long = short, long
        self.config = long.config  # what export reads: the long horizon's frames and nodes
        tail = long.config.horizon - short.config.horizon
        fade = (1.0 - torch.arange(1, tail + 1, dtype=torch.float32) / blend_frames).clamp(min=0.0)
        self.register_buffer("fade", fade[None, :, None])

    def forward(self, poses: torch.Tensor) -> torch.Tensor:
        first, long = self.short(poses), self.long(poses)
        frames = first.shape[1]
        offset = first[:, frames - 1:frames] - long[:, frames - 1:frames]
        return torch.cat([first, long[:, frames:] + self.fade * offset], dim=1)
