"""Exp-map text rows -> joint positions (mm) for a named skeleton; the numpy core is shared with the service."""

from __future__ import annotations

import numpy as np

from model.skeleton import Skeleton
from service.core.kinematics import expmap_to_rotmat, forward_kinematics_tree

__all__ = ["expmap_to_rotmat", "forward_kinematics"]


def forward_kinematics(rows: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(frames, values_per_frame) exp-map rows -> (frames, joints, 3) positions in mm (see forward_kinematics_tree)."""
    return forward_kinematics_tree(rows, skeleton.parents, skeleton.offsets_mm)
