"""Training batches: every training window as a start row into one (rows, nodes) tensor, so a batch is a gather.

With a speed range, the rows are the recordings' 50 fps frames (both 25 fps samplings, interleaved) and every
window is played at its own random rate, read between rows by linear interpolation: a subject who walks 10%
faster or slower than the training subjects is then not new to the network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from model.data import Sequence
from model.data.expmap_text import FRAME_STEP
from model.evaluation import Scorer
from model.windows import training_windows

MAX_SPEED = 0.5  # rates from 0.5x to 1.5x at most: beyond that, walking is no longer walking


def _stack(parts: list[np.ndarray]) -> tuple[torch.Tensor, list[int]]:
    """(frames, nodes) arrays as one float32 tensor, plus each one's first row."""
    offsets = np.cumsum([0] + [len(p) for p in parts[:-1]]).tolist()
    return torch.from_numpy(np.concatenate(parts).astype(np.float32)), offsets


def _nodes(sequence_frames: np.ndarray, measure: Scorer) -> np.ndarray:
    """A recording's network nodes (used joints' coordinates, or moving angle dims), (frames, nodes)."""
    return measure.observe(sequence_frames[None], len(sequence_frames))[0]


def recordings_at_50fps(sequences: list[Sequence]) -> list[np.ndarray]:
    """Each recording's two 25 fps samplings (phases 0 and 1) interleaved back into its 50 fps frames.

    Every recording must come with both samplings (mgcn-train --phases 2): a rate is a step between 50 fps
    frames, and half of them would be missing otherwise.
    """
    samplings: dict[tuple[str, str, int], dict[int, np.ndarray]] = {}
    for sequence in sequences:
        key = (sequence.folder, sequence.action, sequence.subaction)
        samplings.setdefault(key, {})[sequence.phase] = sequence.frames
    recordings = []
    for key, phases in samplings.items():
        if set(phases) != set(range(FRAME_STEP)):
            raise ValueError(f"{key}: a speed range needs both 25 fps samplings of every recording (--phases 2)")
        even, odd = phases[0], phases[1]
        frames = np.empty((len(even) + len(odd), *even.shape[1:]), even.dtype)
        frames[0::2], frames[1::2] = even, odd
        recordings.append(frames)
    return recordings


@dataclass
class TrainingWindows:
    """Every training window of `length` 25 fps frames, and how to gather a batch of them."""

    rows: torch.Tensor  # (rows, nodes): 25 fps frames, or 50 fps ones with a speed range
    starts: torch.Tensor  # each window's first row
    steps: torch.Tensor  # 0 .. length - 1
    speed: float = 0.0  # > 0: each window plays at a rate drawn uniformly from [1 - speed, 1 + speed]

    @classmethod
    def build(cls, sequences: list[Sequence], measure: Scorer, length: int, stride: int, device: torch.device,
              speed: float = 0.0) -> TrainingWindows:
        """Windows every `stride` rows; with a speed range, of every recording's 50 fps frames, each window
        starting early enough to be read at the fastest rate."""
        if not 0 <= speed <= MAX_SPEED:
            raise ValueError(f"speed must be between 0 and {MAX_SPEED}, got {speed}")
        if not speed:
            recordings = [_nodes(s.frames, measure) for s in sequences]
            span = length
        else:
            recordings = [_nodes(frames, measure) for frames in recordings_at_50fps(sequences)]
            span = math.ceil(FRAME_STEP * (1 + speed) * (length - 1)) + 1  # rows the fastest window reads
        rows, offsets = _stack(recordings)
        starts = [offsets[i] + s for i, s in training_windows([len(r) for r in recordings], span, stride)]
        return cls(rows.to(device), torch.tensor(starts, dtype=torch.long, device=device),
                   torch.arange(length, device=device), speed)

    def __len__(self) -> int:
        return len(self.starts)

    def batch(self, indices: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """(len(indices), length, nodes); with a speed range, the rates are drawn from `generator`."""
        starts = self.starts[indices][:, None]
        if not self.speed:
            return self.rows[starts + self.steps]
        rates = 1 + self.speed * (2 * torch.rand(len(indices), generator=generator, dtype=torch.float64) - 1)
        offsets = FRAME_STEP * rates.to(self.rows.device)[:, None] * self.steps  # rows after the start, fractional
        below = offsets.floor()
        weight = (offsets - below).to(self.rows.dtype)[..., None]
        lower = starts + below.long()
        upper = (lower + 1).clamp(max=len(self.rows) - 1)  # only ever weighted 0 past a window's last row
        return torch.lerp(self.rows[lower], self.rows[upper], weight)
