"""The network's typed configuration: the paper's sizes, a real-time size, and the Table V ablations."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from model.windows import INPUT_FRAMES


@dataclass(frozen=True)
class MGCNConfig:
    skeleton: str = "h36m"
    representation: Literal["positions", "expmap"] = "positions"  # joint positions (mm) or joint angles (rad)
    input_frames: int = INPUT_FRAMES
    horizon: int = 10  # predicted frames at 25 fps: 10 (400 ms) or 25 (1 s)
    feature_dim: int = 256
    gcn_blocks: int = 6  # residual blocks of two graph convolutions, per scale and SIM stack
    sim_stacks: int = 3
    stm_hidden: int = 16
    cross_hidden: int = 512  # hidden width of the cross-scale attention MLPs
    dropout: float = 0.3
    stm: Literal["mlp", "mean"] = "mlp"  # "mean": Table V's mean-pooling instead of STM
    cross_scale: bool = True  # False: Table V's "no CS-B"
    decoder: Literal["coarse_to_fine", "parallel"] = "coarse_to_fine"

    def __post_init__(self) -> None:
        if self.stm not in ("mlp", "mean"):
            raise ValueError(f"stm must be 'mlp' or 'mean', got {self.stm!r}")
        if self.decoder not in ("coarse_to_fine", "parallel"):
            raise ValueError(f"decoder must be 'coarse_to_fine' or 'parallel', got {self.decoder!r}")
        if self.horizon < 1 or self.input_frames < 1:
            raise ValueError("input_frames and horizon must be positive")

    @property
    def sequence_frames(self) -> int:
        return self.input_frames + self.horizon

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


PRESETS: dict[str, MGCNConfig] = {
    "paper": MGCNConfig(),
    # Real-time CPU size, in the cost class of all-MLP peers (tens of MFLOP a prediction).
    "small": MGCNConfig(feature_dim=64, gcn_blocks=2, sim_stacks=2, cross_hidden=64, dropout=0.1),
}


def make_config(preset: str = "paper", **overrides: Any) -> MGCNConfig:
    """A preset with fields replaced; unknown presets or fields are errors, not silently ignored."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    unknown = set(overrides) - {f.name for f in dataclasses.fields(MGCNConfig)}
    if unknown:
        raise ValueError(f"unknown config fields: {sorted(unknown)}")
    return dataclasses.replace(PRESETS[preset], **overrides)
