"""The stream's binary frames (encoding 'f32'), little-endian: poses in, predictions out."""

from __future__ import annotations

import struct

import numpy as np

from service.core.errors import InvalidPoses
from service.runtime.engine import Forecast

POSE_HEADER = struct.Struct("<q")  # pose: int64 seq, then float32 joints*3
PREDICTION_HEADER = struct.Struct("<qf")  # prediction: int64 seq, float32 latency_ms, then float32 frames
JOINT_BYTES = 3 * 4  # x, y, z as float32


def binary_layout(radius: bool, positions: bool) -> dict[str, str]:
    """The ready message's description of the binary frames this stream will get."""
    prediction = "int64 seq, float32 latency_ms, then float32 frames_shape"
    prediction += ", then float32 positions_shape" if positions else ""
    prediction += (", then float32 radius_shape, then float32 observed coverage (coverage_shape, NaN: none scored "
                   "yet), then uint32 scored (coverage_shape)") if radius else ""
    return {"pose": "int64 seq, then float32 pose_shape, little-endian", "prediction": prediction}


def pose_seq(data: bytes) -> int | None:
    """The sequence number at the head of a binary pose, or None if the frame is too short to hold one."""
    return POSE_HEADER.unpack_from(data)[0] if len(data) >= POSE_HEADER.size else None


def decode_pose(data: bytes, joints: int) -> tuple[int, np.ndarray]:
    """A binary pose of `joints` x 3 float32 -> (seq, (1, joints, 3) pose); a wrong size raises InvalidPoses,
    whose message names the joint shapes expected and received."""
    expected = POSE_HEADER.size + JOINT_BYTES * joints
    if len(data) != expected:
        values = len(data) - POSE_HEADER.size
        if values >= 0 and values % JOINT_BYTES == 0:
            got = f"{values // JOINT_BYTES} joints' worth ({len(data)} bytes)"
        else:
            got = f"{len(data)} bytes: not a sequence number followed by whole joints"
        raise InvalidPoses(f"a binary pose is {joints} joints x 3 float32 ({expected} bytes with its sequence "
                           f"number); got {got}")
    (seq,) = POSE_HEADER.unpack_from(data)
    return seq, np.frombuffer(data, dtype="<f4", offset=POSE_HEADER.size).reshape(1, joints, 3)


def encode_prediction(seq: int, latency_ms: float, forecast: Forecast) -> bytes:
    """Header, frames, an angle model's positions (output 'both'), then the radii and their observed coverage."""
    parts = [PREDICTION_HEADER.pack(seq, latency_ms), forecast.frames.astype("<f4").tobytes()]
    parts += [a.astype("<f4").tobytes() for a in (forecast.positions, forecast.radius) if a is not None]
    if forecast.observed is not None:
        coverage = [np.nan if v is None else v for v in forecast.observed["observed_coverage"]]
        parts += [np.asarray(coverage, "<f4").tobytes(), np.asarray(forecast.observed["scored"], "<u4").tobytes()]
    return b"".join(parts)
