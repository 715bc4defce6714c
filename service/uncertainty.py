"""Radii from a model card's conformal calibration, with numpy: how far each predicted joint may be off.

radius[frame][joint] = quantile(level)[frame][joint] * (the joint's mean speed over its last observed steps
+ floor) ** strength[frame], the quantiles interpolated linearly between the calibrated levels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.errors import UnsupportedUncertainty


@dataclass(frozen=True)
class Calibration:
    coverages: np.ndarray  # (levels,) increasing
    quantiles: np.ndarray  # (levels, horizon, joints) score quantiles
    strengths: np.ndarray  # (horizon,) power of the speed scale per future frame
    floor_mm: float
    speed_steps: int

    @classmethod
    def from_card(cls, entry: dict) -> "Calibration":
        return cls(np.asarray(entry["coverages"], np.float64), np.asarray(entry["quantiles"], np.float64),
                   np.asarray(entry["strengths"], np.float64), float(entry["floor_mm"]), int(entry["speed_steps"]))

    @property
    def levels(self) -> list[float]:
        return self.coverages.tolist()

    def check(self, coverage: float) -> None:
        low, high = self.coverages[0], self.coverages[-1]
        if not low <= coverage <= high:
            raise UnsupportedUncertainty(f"uncertainty {coverage} is outside the calibrated range {low}-{high}",
                                         {"range": [float(low), float(high)], "levels": self.levels})

    def radii(self, windows: np.ndarray, coverage: float, horizon: int) -> np.ndarray:
        """(n, input_frames, joints*3) model-frame mm windows -> (n, horizon, joints) radii in mm."""
        self.check(coverage)
        upper = min(int(np.searchsorted(self.coverages, coverage)), len(self.coverages) - 1)
        lower = max(upper - 1, 0)
        span = self.coverages[upper] - self.coverages[lower]
        weight = 0.0 if span == 0 else (coverage - self.coverages[lower]) / span
        quantile = (1 - weight) * self.quantiles[lower, :horizon] + weight * self.quantiles[upper, :horizon]
        joints = windows.reshape(len(windows), windows.shape[1], -1, 3)[:, -self.speed_steps - 1:]
        speed = np.linalg.norm(np.diff(joints, axis=1), axis=-1).mean(axis=1) + self.floor_mm  # (n, joints)
        return quantile[None] * speed[:, None, :] ** self.strengths[None, :horizon, None]
