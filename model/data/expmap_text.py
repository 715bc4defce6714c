"""The exp-map text format: one frame a line, comma-separated floats, optionally gzipped."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.kinematics import expmap_to_rotmat, forward_kinematics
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


def root_trajectory(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame root steps (Human3.6M's files: each frame's translation in the previous frame's root frame and
    its rotation relative to that frame) -> (frames, 3, 3) absolute root rotations and (frames, 3) positions,
    from the identity at the origin, as Martinez et al.'s revert_coordinate_space accumulates them."""
    steps = expmap_to_rotmat(rows[:, 3:6])
    rotations, positions = np.empty((len(rows), 3, 3)), np.empty((len(rows), 3))
    rotation, position = np.eye(3), np.zeros(3)
    for frame, (step, translation) in enumerate(zip(steps, rows[:, :3])):
        position = position + translation @ rotation  # row vectors: R_prev^T t as a column
        rotation = step @ rotation
        rotations[frame], positions[frame] = rotation, position
    return rotations, positions


FLOOR_SPAN_MM = 1000.0  # floor contacts spread this far along a direction fix the floor's slope along it


def levelled(world: np.ndarray, feet: list[int]) -> np.ndarray:
    """A recording whose frame tilts (accumulated root steps start from its first pose's pelvis, not from the
    vertical), turned so that its floor is level: a plane through each frame's lowest foot joint, its slope
    fitted along each principal direction of the contacts that they span FLOOR_SPAN_MM or more (a walk up and
    down a line fixes one slope; sitting or standing none, and is left as it is)."""
    heights = world[:, feet, 1]
    low = world[np.arange(len(world)), np.asarray(feet)[heights.argmin(axis=1)]]
    ground = low[:, [0, 2]] - low[:, [0, 2]].mean(axis=0)
    _, directions = np.linalg.eigh(np.cov(ground.T))
    along = ground @ directions  # the contacts' coordinates along their principal directions
    slopes = np.zeros(2)
    for k in range(2):
        if np.percentile(along[:, k], 95) - np.percentile(along[:, k], 5) >= FLOOR_SPAN_MM:
            slopes[k] = np.polyfit(along[:, k], low[:, 1], 1)[0]
    if not slopes.any():
        return world
    slope_x, slope_z = directions @ slopes  # the height's gradient over x and z
    normal = np.array([-slope_x, 1.0, -slope_z]) / np.linalg.norm([slope_x, 1.0, slope_z])
    axis = np.cross(normal, [0.0, 1.0, 0.0])  # turns the normal onto +y by the angle between them
    turn = expmap_to_rotmat(axis / max(np.linalg.norm(axis), 1e-12) * np.arccos(np.clip(normal[1], -1.0, 1.0)))
    return world @ turn.T


def rows_to_world_positions(rows: np.ndarray, skeleton: Skeleton, frame_step: int = FRAME_STEP) -> np.ndarray:
    """FK to mm with the global motion kept, then 50 -> 25 fps: the poses a client sending `"frame": "world"`
    would see, y up. Per-frame root steps are accumulated over the whole recording first and its floor
    levelled."""
    if skeleton.root_motion == "absolute":
        return forward_kinematics(rows[::frame_step], skeleton).astype(np.float32)
    rotations, positions = root_trajectory(rows)
    local = rows.copy()
    local[:, :6] = 0.0  # the body about its root, which the trajectory then turns and moves
    body = forward_kinematics(local, skeleton)
    world = levelled(np.einsum("fjc,fcd->fjd", body, rotations) + positions[:, None], skeleton.feet)
    return world[::frame_step].astype(np.float32)


def load_positions(path: Path, skeleton: Skeleton) -> np.ndarray:
    """One exp-map file -> (frames, joints, 3) float32 positions in mm at 25 fps."""
    return rows_to_positions(read_rows(path, skeleton.values_per_frame), skeleton)


def rows_to_upright_positions(rows: np.ndarray, skeleton: Skeleton, frame_step: int = FRAME_STEP) -> np.ndarray:
    """The world-frame poses with each frame's root translation and heading removed and the body's tilt kept: what
    the service hands a model for a world-frame request (`service.core.frames.upright`)."""
    from service.core.frames import upright

    return upright(rows_to_world_positions(rows, skeleton, frame_step).astype(np.float64),
                   skeleton.hips)[0].astype(np.float32)
