"""Online adaptive radii for one stream or session: the service scores its own radii as the true poses arrive.

Each future frame h has a log-scale correction theta[h]; a prediction's radii are the calibrated radii times
exp(theta[h]). When the true pose for frame h of an earlier prediction arrives, theta[h] moves by
rate * (missed - (1 - coverage)), `missed` being the fraction of that frame's predicted joints outside their
radius. This is adaptive conformal inference (Gibbs and Candes, 2021) on log radii: for any stream whose radii
need at most 10 times the calibrated ones, each frame's long-run miss rate goes to 1 - coverage, the gap
shrinking as (theta's range + rate) / (rate * n) over n scored predictions. Joints whose calibrated radius is 0
(fixed in the model frame) are not scored.

The state is bounded: the last `horizon` predictions and poses, and three numbers a frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ADAPT_RATE = 0.05  # theta's step per scored prediction: about 50 poses to double a radius that misses often
MAX_LOG_SCALE = math.log(10.0)  # radii stay within 1/10 and 10 times the calibrated ones
_STATE = (("log_scale", "<f8"), ("scored", "<i8"), ("covered", "<f8"), ("due_for", "<i8"), ("due_frames", "<f4"),
          ("due_radius", "<f4"), ("seen_at", "<i8"), ("poses", "<f4"))  # to_bytes order and little-endian types


@dataclass
class OnlineRadii:
    """One stream's corrections, its record of coverage, and what it still has to score."""

    coverage: float
    horizon: int
    joints: int
    adapt: bool = True
    rate: float = ADAPT_RATE

    def __post_init__(self) -> None:
        h, j = self.horizon, self.joints
        self.log_scale = np.zeros(h)  # theta per future frame
        self.scored = np.zeros(h, np.int64)  # predictions scored at each future frame
        self.covered = np.zeros(h)  # their summed fractions of joints inside the radius
        # what each coming pose will be compared with, slot = pose number % horizon, column = future frame - 1:
        self.due_for = np.full((h, h), -1, np.int64)  # the pose number a prediction's frame is for (-1: none)
        self.due_frames = np.zeros((h, h, j, 3), np.float32)
        self.due_radius = np.zeros((h, h, j), np.float32)  # the radii that frame was sent with
        self.seen_at = np.full(h, -1, np.int64)  # the latest poses' numbers, slot = pose number % horizon
        self.poses = np.zeros((h, j, 3), np.float32)  # ... and the poses

    def observe(self, poses: np.ndarray, count: int) -> None:
        """The newest (n, joints, 3) poses, numbered count - n + 1 .. count, in the predictions' units and
        layout: scores the held predictions' frames for them, then keeps them for predictions still to come."""
        poses = np.asarray(poses, np.float32)
        first = count - len(poses) + 1
        numbers = np.arange(first, min(count, first + self.horizon - 1) + 1)  # held predictions end by then
        slots = numbers % self.horizon
        due = self.due_for[slots] == numbers[:, None]  # (poses, frames): a held prediction's frame is for it
        if due.any():
            difference = self.due_frames[slots] - poses[:len(numbers), None]
            radius = self.due_radius[slots]
            predicted = radius > 0  # joints fixed in the model frame (radius 0) are not scored
            inside = ((difference * difference).sum(axis=-1) <= radius * radius) & predicted
            joints = predicted.sum(axis=-1)
            scored = due & (joints > 0)
            covered = np.where(scored, inside.sum(axis=-1) / np.maximum(joints, 1), 0.0)
            self.scored += scored.sum(axis=0)
            self.covered += covered.sum(axis=0)
            if self.adapt:
                step = self.rate * (self.coverage * scored.sum(axis=0) - covered.sum(axis=0))
                self.log_scale = np.minimum(np.maximum(self.log_scale + step, -MAX_LOG_SCALE), MAX_LOG_SCALE)
        self.due_for[slots] = -1
        latest = np.arange(max(first, count - self.horizon + 1), count + 1)
        self.seen_at[latest % self.horizon] = latest
        self.poses[latest % self.horizon] = poses[len(poses) - len(latest):]

    def issue(self, frames: np.ndarray, radius: np.ndarray, count: int) -> np.ndarray:
        """A prediction made after pose `count`: (horizon, joints, 3) frames and their (horizon, joints)
        calibrated radii -> the radii to send (corrected where adapt is on); held until its truth arrives."""
        sent = radius * np.exp(self.log_scale)[:, None] if self.adapt else np.asarray(radius, np.float64)
        frame = np.arange(self.horizon)
        target = count + 1 + frame
        self.due_for[target % self.horizon, frame] = target
        self.due_frames[target % self.horizon, frame] = frames
        self.due_radius[target % self.horizon, frame] = sent
        early = self.seen_at > count  # poses that came while the prediction was being made (a stream's next pose)
        if early.any():
            self.observe(self.poses[early][np.argsort(self.seen_at[early])], int(self.seen_at.max()))
        return sent

    def observed(self) -> np.ndarray:
        """(horizon,) the fraction of scored joints inside their radius so far, per future frame (NaN: none yet)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.scored > 0, self.covered / np.maximum(self.scored, 1), np.nan)

    def report(self) -> dict:
        """The answer's fields: observed coverage per future frame (None before any is scored) and counts."""
        observed = self.observed()
        return {"observed_coverage": [None if math.isnan(v) else round(float(v), 4) for v in observed],
                "scored": self.scored.tolist()}

    def to_bytes(self) -> bytes:
        """The whole state for a session store: horizon and joints (int64), then the arrays of _STATE."""
        header = np.array([self.horizon, self.joints], "<i8").tobytes()
        return header + b"".join(np.ascontiguousarray(getattr(self, name), dtype).tobytes() for name, dtype in _STATE)

    @classmethod
    def from_bytes(cls, data: bytes, coverage: float, adapt: bool) -> OnlineRadii:
        horizon, joints = (int(v) for v in np.frombuffer(data[:16], "<i8")) if len(data) >= 16 else (0, 0)
        state = cls(coverage, max(horizon, 1), max(joints, 1), adapt)
        sizes = [getattr(state, name).size * np.dtype(dtype).itemsize for name, dtype in _STATE]
        if horizon < 1 or joints < 1 or len(data) != 16 + sum(sizes):
            raise ValueError(f"{len(data)} bytes are not an online radii state")
        offset = 16
        for (name, dtype), size in zip(_STATE, sizes):
            current = getattr(state, name)
            values = np.frombuffer(data, dtype, current.size, offset)
            setattr(state, name, values.reshape(current.shape).astype(current.dtype))
            offset += size
        return state
