"""Window selection: every training window, and the literature's test protocols.

`srnn8` and `256` are Human3.6M's (the SRNN draws, 4 or 128 per sub-action pair); `cmu` is the official CMU
test rule of LTD and MGCN (8 draws per test file); `all` is every window, used to select CMU models on the
held-out training files.
"""

from __future__ import annotations

import numpy as np

from model.data import Sequence

INPUT_FRAMES = 10
SRNN_SEED = 1234567890
SRNN_DRAWS = {"srnn8": 4, "256": 128}  # draws per sub-action
CMU_DRAWS_PER_FILE = 8
PROTOCOLS = ("srnn8", "256", "cmu", "all")


def training_windows(frame_counts: list[int], length: int, stride: int = 1) -> np.ndarray:
    """(recording index, start frame) of every window of `length` frames, every `stride` frames, in recordings
    of `frame_counts` frames."""
    pairs = [
        (i, start)
        for i, frames in enumerate(frame_counts)
        for start in range(0, frames - length + 1, stride)
    ]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def srnn_starts(frames_1: int, frames_2: int, draws_per_subaction: int) -> list[tuple[int, int]]:
    """(sub-action 1 or 2, start frame) pairs of the SRNN protocol, reproducible from its fixed seed.

    One random state per action; each draw picks a frame in sub-action 1 then one in sub-action 2,
    and the window starts so that its 10 observed frames end 50 frames after the drawn frame.
    """
    rng = np.random.RandomState(SRNN_SEED)
    starts = []
    for _ in range(draws_per_subaction):
        draw_1 = rng.randint(16, frames_1 - 150)
        draw_2 = rng.randint(16, frames_2 - 150)
        starts.append((1, draw_1 + 50 - INPUT_FRAMES))
        starts.append((2, draw_2 + 50 - INPUT_FRAMES))
    return starts


def cmu_starts(frames: int) -> list[int]:
    """Window starts of the official CMU test in one file of `frames` frames (25 fps).

    A fresh random state per file draws idx in [0, frames - 75) eight times; the window's 10 observed frames
    start at idx + 40, whatever the horizon, so 10- and 25-frame models are scored on the same windows.
    A file of 75 frames or fewer has no window.
    """
    if frames <= 75:
        return []
    rng = np.random.RandomState(SRNN_SEED)
    return [rng.randint(0, frames - 75) + 50 - INPUT_FRAMES for _ in range(CMU_DRAWS_PER_FILE)]


def protocol_windows(sequences: list[Sequence], action: str, protocol: str, length: int,
                     lead: int = 0) -> np.ndarray:
    """(windows, lead + length, joints, 3) test windows of one action under `srnn8`, `256`, `cmu` or `all`.

    `srnn8` and `256` alternate between sub-actions 1 and 2 (H3.6M); where an action has a single
    recording, both draws come from it. `cmu` draws from every file of the action in turn.
    An action without files gives an empty array.
    `lead` frames of extra history start each window earlier, so that a model that observes more frames
    is scored on exactly the same future frames.
    """
    recordings = sorted((s.subaction, s.frames) for s in sequences if s.action == action)
    if not recordings:
        return np.zeros((0, lead + length, 0, 3), np.float32)
    if protocol == "all":
        picked = [(p, start) for _, p in recordings for start in range(lead, len(p) - length + 1)]
    elif protocol == "cmu":
        picked = [(p, start) for _, p in recordings for start in cmu_starts(len(p))]
    elif protocol in SRNN_DRAWS:
        first, second = recordings[0][1], recordings[min(1, len(recordings) - 1)][1]
        long_enough = min(len(first), len(second)) >= 170  # the draws come from [16, frames - 150)
        picked = [(first if sub == 1 else second, start)
                  for sub, start in srnn_starts(len(first), len(second), SRNN_DRAWS[protocol])] if long_enough else []
    else:
        raise ValueError(f"unknown protocol {protocol!r}; known: {PROTOCOLS}")
    if not picked:
        return np.zeros((0, lead + length, recordings[0][1].shape[1], 3), np.float32)
    if min(start for _, start in picked) < lead:
        raise ValueError(f"{action}: {lead} frames of extra history reach before the recording's start")
    return np.stack([positions[start - lead:start + length] for positions, start in picked])
