"""Online adaptive radii for one stream or session: the service scores its own radii as the true poses arrive.

Each future frame h has a log-scale correction theta[h]; a prediction's radii are the calibrated radii times
exp(theta[h]). When the true pose for frame h of an earlier prediction arrives, theta[h] moves by
rate * (missed - (1 - coverage)), `missed` being the fraction of that frame's predicted joints outside their
radius. This is adaptive conformal inference (Gibbs and Candes, 2021) on log radii: for any stream whose radii
need at most 10 times the calibrated ones, each frame's long-run miss rate goes to 1 - coverage, the gap
shrinking as (theta's range + rate) / (rate * n) over n scored predictions. Joints whose calibrated radius is 0
(fixed in the model frame) are not scored.

The state is bounded: the last `horizon` predictions and poses, and a few numbers a frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

ADAPT_RATE = 0.05  # theta's step per scored prediction: about 50 poses to double a radius that misses often
MAX_LOG_SCALE = math.log(10.0)  # radii stay within 1/10 and 10 times the calibrated ones
# to_bytes' order and little-endian types
_STATE = (("log_scale", "<f8"), ("scored", "<i8"), ("covered", "<f8"), ("due_for", "<i8"), ("due_frames", "<f4"),
          ("due_limit", "<f4"), ("due_joints", "<i8"), ("seen_at", "<i8"), ("poses", "<f4"))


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
        self.due_limit = np.full((h, h, j), -1.0, np.float32)  # the radii it was sent with, squared (-1: radius 0)
        self.due_joints = np.zeros((h, h), np.int64)  # how many of them are scored (radius > 0)
        self.seen_at = np.full(h, -1, np.int64)  # the latest poses' numbers, slot = pose number % horizon
        self.poses = np.zeros((h, j, 3), np.float32)  # ... and the poses
        self._frame = np.arange(h)

    def observe(self, poses: np.ndarray, count: int) -> None:
        """The newest (n, joints, 3) poses, numbered count - n + 1 .. count, in the predictions' units and
        layout: scores the held predictions' frames for them, then keeps them for predictions still to come."""
        poses = np.asarray(poses, np.float32)
        first = count - len(poses) + 1
        for number in range(first, min(count, first + self.horizon - 1) + 1):  # held predictions end by then
            self._score(number, poses[number - first])
        for number in range(max(first, count - self.horizon + 1), count + 1):
            self.seen_at[number % self.horizon] = number
            self.poses[number % self.horizon] = poses[number - first]

    def issue(self, frames: np.ndarray, radius: np.ndarray, count: int) -> np.ndarray:
        """A prediction made after pose `count`: (horizon, joints, 3) frames and their (horizon, joints)
        calibrated radii -> the radii to send (corrected where adapt is on); held until its truth arrives."""
        sent = radius * np.exp(self.log_scale)[:, None] if self.adapt else np.asarray(radius, np.float64)
        target = count + 1 + self._frame
        rows = target % self.horizon
        self.due_for[rows, self._frame] = target
        self.due_frames[rows, self._frame] = frames
        self.due_limit[rows, self._frame] = np.where(sent > 0, sent * sent, -1.0)
        self.due_joints[rows, self._frame] = (sent > 0).sum(axis=1)
        if self.seen_at.max() > count:  # poses that came while the prediction was being made (a stream's next)
            for number in sorted(int(n) for n in self.seen_at if n > count):
                self._score(number, self.poses[number % self.horizon])
        return sent

    def _score(self, number: int, truth: np.ndarray) -> None:
        """Pose `number`, (joints, 3), against every held prediction's frame for it; then lets go of them."""
        slot = number % self.horizon
        due = self.due_for[slot] == number  # (frames,): which held predictions have a frame for this pose
        self.due_for[slot] = -1
        if not due.any():
            return
        difference = self.due_frames[slot] - truth
        inside = (np.einsum("hjc,hjc->hj", difference, difference) <= self.due_limit[slot]).sum(axis=1)
        joints = self.due_joints[slot]
        scored = due & (joints > 0)  # a frame of joints fixed in the model frame (radius 0) says nothing
        covered = scored * inside / np.maximum(joints, 1)
        self.scored += scored
        self.covered += covered
        if self.adapt:
            step = self.rate * (self.coverage * scored - covered)
            self.log_scale = np.clip(self.log_scale + step, -MAX_LOG_SCALE, MAX_LOG_SCALE)

    def observed(self) -> np.ndarray:
        """(horizon,) the fraction of scored joints inside their radius so far, per future frame (NaN: none yet)."""
        return np.divide(self.covered, self.scored, out=np.full(self.horizon, np.nan), where=self.scored > 0)

    def report(self) -> dict:
        """The answer's fields: observed coverage per future frame (None before any is scored) and counts."""
        observed = np.round(self.observed(), 4).tolist()  # rounded at once; NaN (none scored) != itself
        return {"observed_coverage": [None if v != v else v for v in observed], "scored": self.scored.tolist()}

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
