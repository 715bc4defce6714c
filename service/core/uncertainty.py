"""Radii from a model card's conformal calibration, with numpy: how far each predicted joint may be off.

radius[frame][joint] = quantile(level)[frame][joint] * scale[joint] ** strength[frame], the quantiles
interpolated linearly between the calibrated levels. The scale is a joint's mean speed over its last observed
steps plus a floor; in the world frame, plus the root's last step, over the full tree. model.calibration
computes the quantiles with these same scale functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core.errors import UnsupportedUncertainty


def joint_speed(rows: np.ndarray, steps: int) -> np.ndarray:
    """(n, frames, joints*3) mm -> (n, joints): mean speed over the last `steps` steps, mm a frame."""
    joints = rows.reshape(len(rows), rows.shape[1], -1, 3)[:, -steps - 1:]
    return np.linalg.norm(np.diff(joints, axis=1), axis=-1).mean(axis=1)


def model_frame_scale(rows: np.ndarray, steps: int, floor_mm: float) -> np.ndarray:
    return joint_speed(rows, steps) + floor_mm


def world_frame_scale(rows: np.ndarray, motion: np.ndarray, steps: int, floor_mm: float, used_joints: list[int],
                      full_tree_joints: int) -> np.ndarray:
    """(n, full_tree_joints): model-frame speed (0 for joints fixed in the model frame) + the root's last step
    (motion (n, >=2, 4): root xyz + heading) + the floor."""
    speed = np.zeros((len(rows), full_tree_joints))
    speed[:, used_joints] = joint_speed(rows, steps)
    return speed + np.linalg.norm(motion[:, -1, :3] - motion[:, -2, :3], axis=-1)[:, None] + floor_mm


@dataclass(frozen=True)
class Levels:
    """Score quantiles of one frame of reference."""

    coverages: np.ndarray  # (levels,) increasing
    quantiles: np.ndarray  # (levels, horizon, joints)
    strengths: np.ndarray  # (horizon,) power of the scale per future frame

    @classmethod
    def from_card(cls, entry: dict) -> Levels:
        return cls(*(np.asarray(entry[k], np.float64) for k in ("coverages", "quantiles", "strengths")))

    def radii(self, scale: np.ndarray, coverage: float, horizon: int) -> np.ndarray:
        """(n, joints) scales -> (n, horizon, joints) radii."""
        upper = min(int(np.searchsorted(self.coverages, coverage)), len(self.coverages) - 1)
        lower = max(upper - 1, 0)
        span = self.coverages[upper] - self.coverages[lower]
        weight = 0.0 if span == 0 else (coverage - self.coverages[lower]) / span
        quantile = (1 - weight) * self.quantiles[lower, :horizon] + weight * self.quantiles[upper, :horizon]
        return quantile[None] * scale[:, None, :] ** self.strengths[None, :horizon, None]


@dataclass(frozen=True)
class Calibration:
    model: Levels  # radii of the model's joints in the model frame
    world: Levels | None  # radii of the full tree in the world frame, root extrapolation included
    floor_mm: float
    speed_steps: int

    @classmethod
    def from_card(cls, entry: dict) -> Calibration:
        world = Levels.from_card(entry["world"]) if entry.get("world") else None
        return cls(Levels.from_card(entry), world, float(entry["floor_mm"]), int(entry["speed_steps"]))

    @property
    def levels(self) -> list[float]:
        return self.model.coverages.tolist()

    def check(self, coverage: float, world: bool = False) -> Levels:
        """The levels that give radii at `coverage` in the frame asked; UnsupportedUncertainty where none do."""
        levels = self.world if world else self.model
        if levels is None:
            raise UnsupportedUncertainty("this model's radii are calibrated in the model frame only; recalibrate "
                                         "it (mgcn-calibrate) for world-frame radii")
        low, high = self.model.coverages[0], self.model.coverages[-1]
        if not low <= coverage <= high:
            raise UnsupportedUncertainty(f"uncertainty {coverage} is outside the calibrated range {low}-{high}",
                                         {"range": [float(low), float(high)], "levels": self.levels})
        return levels

    def radii(self, windows: np.ndarray, coverage: float, horizon: int) -> np.ndarray:
        """(n, input_frames, joints*3) model-frame mm windows -> (n, horizon, joints) radii in mm."""
        self.check(coverage)
        return self.model.radii(model_frame_scale(windows, self.speed_steps, self.floor_mm), coverage, horizon)

    def world_radii(self, windows: np.ndarray, motion: np.ndarray, coverage: float, horizon: int,
                    used_joints: list[int], full_tree_joints: int) -> np.ndarray:
        """The same windows and their root motion (n, >=2, 4) -> (n, horizon, full_tree_joints) world radii, mm."""
        world = self.check(coverage, world=True)
        scale = world_frame_scale(windows, motion, self.speed_steps, self.floor_mm, used_joints, full_tree_joints)
        return world.radii(scale, coverage, horizon)
