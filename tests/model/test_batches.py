"""Training batches, played at the recording's rate or at a random one from the 50 fps frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.batches import TrainingWindows, recordings_at_50fps
from model.data import Sequence, get_dataset, load_sequences
from model.data.expmap_text import read_rows, rows_to_positions
from model.evaluation import scorer

H36M = get_dataset("h36m")
LENGTH = 20


def phase_pair(subaction: int, rows: int) -> list[Sequence]:
    """A recording of `rows` 50 fps frames as its two 25 fps samplings. Every coordinate of frame i is i (so a
    window's values reveal where and how fast it was read), plus 1000 times the sub-action on the y axis (so a
    window that ran into the next recording shows it)."""
    frames = np.zeros((rows, 32, 3), np.float32)
    frames[..., 0] = frames[..., 2] = np.arange(rows, dtype=np.float32)[:, None]
    frames[..., 1] = 1000 * subaction
    return [Sequence("S0", "walking", subaction, frames[phase::2], phase) for phase in (0, 1)]


def windows_of(sequences: list[Sequence], speed: float, stride: int = 1) -> TrainingWindows:
    return TrainingWindows.build(sequences, scorer(H36M, "positions"), LENGTH, stride, torch.device("cpu"), speed)


def test_the_two_samplings_interleave_back_into_the_recordings_50fps_frames(synthetic_root):
    path = synthetic_root / "h36m" / "S1" / "walking_1.txt.gz"
    sequences = load_sequences(H36M, [str(path.parent)], actions=["walking"], phases=2)
    recordings = recordings_at_50fps([s for s in sequences if s.subaction == 1])
    assert len(recordings) == 1
    np.testing.assert_array_equal(recordings[0], rows_to_positions(read_rows(path, 99), H36M.skeleton, frame_step=1))


def test_without_a_speed_range_a_window_is_consecutive_25fps_frames():
    sequences = phase_pair(1, 61)[:1]  # 31 frames at 25 fps
    windows = windows_of(sequences, 0.0)
    assert len(windows) == 31 - LENGTH + 1
    batch = windows.batch(torch.arange(len(windows))).numpy()
    x = batch[..., 0]  # the first node is a joint's x coordinate: 2 x the 25 fps frame index
    np.testing.assert_array_equal(x, 2 * (np.arange(len(windows))[:, None] + np.arange(LENGTH)))


def test_a_speed_range_reads_each_window_at_one_rate_inside_the_range_and_inside_its_recording():
    speed = 0.2
    sequences = phase_pair(1, 90) + phase_pair(2, 71)
    windows = windows_of(sequences, speed)
    span = int(np.ceil(2 * (1 + speed) * (LENGTH - 1))) + 1
    assert len(windows) == (90 - span + 1) + (71 - span + 1)  # a window at every 50 fps frame that leaves room
    generator = torch.Generator().manual_seed(0)
    batch = torch.cat([windows.batch(torch.arange(len(windows)), generator) for _ in range(20)]).numpy()
    x, y = batch[..., 0].astype(np.float64), batch[..., 1]
    steps = np.diff(x, axis=1)
    np.testing.assert_allclose(steps, steps[:, :1].repeat(LENGTH - 1, axis=1), atol=1e-3)  # one rate a window
    rates = steps[:, 0] / 2  # in 50 fps frames per 25 fps frame, 2 at the recording's own rate
    assert rates.min() >= 1 - speed - 1e-6 and rates.max() <= 1 + speed + 1e-6
    assert rates.min() < 1 - 0.9 * speed and rates.max() > 1 + 0.9 * speed and abs(rates.mean() - 1) < 0.02
    assert set(np.unique(y)) == {1000.0, 2000.0} and (y == y[:, :1]).all()  # never across two recordings
    assert (x[y[:, 0] == 1000] <= 89).all() and (x[y[:, 0] == 2000] <= 70).all()


def test_the_same_generator_state_gives_the_same_batch_and_the_rates_come_from_it():
    windows = windows_of(phase_pair(1, 90), 0.1)
    indices = torch.arange(len(windows))
    first, second = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    assert torch.equal(windows.batch(indices, first), windows.batch(indices, second))
    assert not torch.equal(windows.batch(indices, first), windows.batch(indices, torch.Generator().manual_seed(4)))


def test_a_speed_range_needs_both_samplings_and_a_sane_size():
    with pytest.raises(ValueError, match="--phases 2"):
        windows_of(phase_pair(1, 90)[:1], 0.1)
    with pytest.raises(ValueError, match="between 0 and 0.5"):
        windows_of(phase_pair(1, 90), 0.6)
