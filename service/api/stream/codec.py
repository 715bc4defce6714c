"""The stream's binary frames (encoding 'f32'), little-endian: poses in, predictions out."""

from __future__ import annotations

import struct

import numpy as np

from service.errors import InvalidPoses

POSE_HEADER = struct.Struct("<q")  # pose: int64 seq, then float32 joints*3
PREDICTION_HEADER = struct.Struct("<qf")  # prediction: int64 seq, float32 latency_ms, then float32 frames


def binary_layout(radius: bool, positions: bool) -> dict[str, str]:
    """The ready message's description of the binary frames this stream will get."""
    prediction = "int64 seq, float32 latency_ms, then float32 frames_shape"
    prediction += ", then float32 positions_shape" if positions else ""
    prediction += ", then float32 radius_shape" if radius else ""
    return {"pose": "int64 seq, then float32 pose_shape, little-endian", "prediction": prediction}


def decode_pose(data: bytes, values: int) -> tuple[int, np.ndarray]:
    """A binary pose of `values` floats -> (seq, (1, joints, 3) pose); a wrong size raises InvalidPoses."""
    expected = POSE_HEADER.size + 4 * values
    if len(data) != expected:
        raise InvalidPoses(f"binary pose must be {expected} bytes (int64 seq, {values} float32), got {len(data)}")
    (seq,) = POSE_HEADER.unpack_from(data)
    return seq, np.frombuffer(data, dtype="<f4", offset=POSE_HEADER.size).reshape(1, -1, 3)


def encode_prediction(seq: int, latency_ms: float, frames: np.ndarray, radius: np.ndarray | None = None,
                      positions: np.ndarray | None = None) -> bytes:
    """Header, frames, an angle model's positions (output 'both'), then the radii when asked."""
    parts = [PREDICTION_HEADER.pack(seq, latency_ms), frames.astype("<f4").tobytes()]
    parts += [a.astype("<f4").tobytes() for a in (positions, radius) if a is not None]
    return b"".join(parts)
