"""The exp-map text format: one frame a line, comma-separated floats, optionally gzipped."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.kinematics import forward_kinematics
from model.skeleton import Skeleton

FRAME_STEP = 2  # 50 -> 25 fps: a recording holds two interleaved 25 fps samplings (phases)


class MalformedFileError(ValueError):
    """A motion file that cannot be read as exp-map rows; the message names file and line."""


def read_rows(path: Path, values_per_frame: int) -> np.ndarray:
    """Reads every line as `values_per_frame` floats; a bad line is an error naming file and line."""
    try:
        rows = np.loadtxt(path, delimiter=",", ndmin=2)
    except ValueError as error:  # numpy's message names the line; we add the file
        raise MalformedFileError(f"{path}: {error}") from None
    if rows.shape[1] != values_per_frame:
        raise MalformedFileError(f"{path}: line 1: expected {values_per_frame} values, got {rows.shape[1]}")
    if not np.isfinite(rows).all():
        line = int(np.argwhere(~np.isfinite(rows))[0, 0]) + 1
        raise MalformedFileError(f"{path}: line {line}: non-finite value")
    return rows


def rows_to_positions(rows: np.ndarray, skeleton: Skeleton, frame_step: int = FRAME_STEP) -> np.ndarray:
    """50 -> 25 fps (every `frame_step`-th frame from the first), global motion removed, FK to mm."""
    rows = rows[::frame_step].copy()
    rows[:, :6] = 0.0  # global translation and root rotation, as the literature does
    return forward_kinematics(rows, skeleton).astype(np.float32)


def rows_to_angles(rows: np.ndarray, frame_step: int = FRAME_STEP) -> np.ndarray:
    """50 -> 25 fps, global translation and rotation zeroed: (frames, values / 3, 3) exp-map triplets."""
    rows = rows[::frame_step].copy()
    rows[:, :6] = 0.0
    return rows.reshape(len(rows), -1, 3)


def rows_to_world_positions(rows: np.ndarray, skeleton: Skeleton, frame_step: int = FRAME_STEP) -> np.ndarray:
    """50 -> 25 fps, FK to mm with the global motion kept, as a client sending `"frame": "world"` poses would
    see them."""
    return forward_kinematics(rows[::frame_step], skeleton).astype(np.float32)


def load_positions(path: Path, skeleton: Skeleton) -> np.ndarray:
    """One exp-map file -> (frames, joints, 3) float32 positions in mm at 25 fps."""
    return rows_to_positions(read_rows(path, skeleton.values_per_frame), skeleton)
