"""Kinematic trees, used joints, twin joints and multiscale component maps, as data.

The numbers are the Human3.6M and CMU mocap skeletons of the motion prediction literature (the exp-map
files' bone offsets, in mm); joints are named after where they sit. Joint indices refer to the full tree;
"used" joints are the ones the network sees, in the order the network's nodes are laid out (joint-major, then x, y, z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Skeleton:
    """One kinematic tree and the views the model and metrics need of it."""

    name: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]  # -1 for the root
    offsets_mm: np.ndarray = field(repr=False)  # (joints, 3) bone offset from the parent
    used_joints: tuple[int, ...]  # joints the network predicts, in node order
    twins: dict[int, int]  # joint -> the joint whose position it always shares
    # Multiscale body components, as lists of positions in `used_joints` (not tree indices).
    components_s2: tuple[tuple[int, ...], ...]
    components_s3: tuple[tuple[int, ...], ...]
    # Which s2 component each s3 component is made of, for the coarse-to-fine decoder.
    s3_to_s2: tuple[tuple[int, ...], ...]
    values_per_frame: int  # columns of the exp-map text format
    hips: tuple[int, int]  # (a, b): the vector from a to b points along +x in the rest pose
    # Subsets of the full tree that other tools produce (name -> full-tree joints, in their order)
    keypoint_layouts: dict[str, tuple[int, ...]] = field(default_factory=dict)
    # How the exp-map files store the root's translation and rotation: "absolute" (CMU), or "per_frame" (Human3.6M,
    # Fragkiadaki et al.'s convention: each frame's step, in the previous frame's root frame)
    root_motion: str = "absolute"
    feet: list[int] = field(default_factory=list)  # the joints that touch the floor (ankles, toes)

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def num_used(self) -> int:
        return len(self.used_joints)

    @property
    def constant_joints(self) -> tuple[int, ...]:
        """Joints neither used nor twins: fixed once the global motion is removed."""
        skip = set(self.used_joints) | set(self.twins)
        return tuple(j for j in range(self.num_joints) if j not in skip)

    def used_names(self) -> list[str]:
        return [self.joint_names[j] for j in self.used_joints]

    def mirrored_used(self) -> list[int]:
        """For each used joint, the used joint on the other side of the body (itself on the midline).

        With x the lateral axis (see `hips`), a mirrored pose is x negated and these joints swapped.
        """
        position = {name: i for i, name in enumerate(self.used_names())}
        swap = {"left_": "right_", "right_": "left_"}
        result = []
        for name in self.used_names():
            side = next((prefix for prefix in swap if name.startswith(prefix)), None)
            result.append(position[swap[side] + name[len(side):]] if side else position[name])
        return result

    def used_parents(self) -> list[int]:
        """Parent of each used joint as a position in `used_joints` (-1: an unused ancestor)."""
        return self.parents_within(self.used_joints)

    def parents_within(self, joints: tuple[int, ...]) -> list[int]:
        """Nearest ancestor of each of `joints` among them, as a position in `joints` (-1: none)."""
        position = {j: i for i, j in enumerate(joints)}
        result = []
        for j in joints:
            p = self.parents[j]
            while p != -1 and p not in position:
                p = self.parents[p]
            result.append(position.get(p, -1))
        return result


def _components_cover(skeleton: Skeleton) -> None:
    for scale in (skeleton.components_s2, skeleton.components_s3):
        members = sorted(i for component in scale for i in component)
        if members != list(range(skeleton.num_used)):
            raise ValueError(f"{skeleton.name}: components must partition the used joints")
    for s3, parts in zip(skeleton.components_s3, skeleton.s3_to_s2):
        if sorted(i for p in parts for i in skeleton.components_s2[p]) != sorted(s3):
            raise ValueError(f"{skeleton.name}: s3 component {s3} is not the union of its s2 parts")


_H36M_OFFSETS = [
    (0.0, 0.0, 0.0), (-132.948591, 0.0, 0.0), (0.0, -442.894612, 0.0), (0.0, -454.206447, 0.0),
    (0.0, 0.0, 162.767078), (0.0, 0.0, 74.999437), (132.948826, 0.0, 0.0), (0.0, -442.894413, 0.0),
    (0.0, -454.20659, 0.0), (0.0, 0.0, 162.767426), (0.0, 0.0, 74.999948), (0.0, 0.1, 0.0),
    (0.0, 233.383263, 0.0), (0.0, 257.077681, 0.0), (0.0, 121.134938, 0.0), (0.0, 115.002227, 0.0),
    (0.0, 257.077681, 0.0), (0.0, 151.034226, 0.0), (0.0, 278.882773, 0.0), (0.0, 251.733451, 0.0),
    (0.0, 0.0, 0.0), (0.0, 0.0, 99.999627), (0.0, 100.000188, 0.0), (0.0, 0.0, 0.0),
    (0.0, 257.077681, 0.0), (0.0, 151.031437, 0.0), (0.0, 278.892924, 0.0), (0.0, 251.72868, 0.0),
    (0.0, 0.0, 0.0), (0.0, 0.0, 99.999888), (0.0, 137.499922, 0.0), (0.0, 0.0, 0.0),
]

H36M = Skeleton(
    name="h36m",
    joint_names=(
        "hips", "right_hip", "right_knee", "right_ankle", "right_toe", "right_toe_end", "left_hip",
        "left_knee", "left_ankle", "left_toe", "left_toe_end", "spine", "thorax", "neck", "head",
        "head_end", "left_shoulder_root", "left_shoulder", "left_elbow", "left_wrist",
        "left_hand_root", "left_thumb", "left_hand", "left_hand_end", "right_shoulder_root",
        "right_shoulder", "right_elbow", "right_wrist", "right_hand_root", "right_thumb",
        "right_hand", "right_hand_end",
    ),
    parents=(-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 13, 14, 12, 16, 17, 18, 19, 20, 19, 22,
             12, 24, 25, 26, 27, 28, 27, 30),
    offsets_mm=np.array(_H36M_OFFSETS),
    used_joints=(2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14, 15, 17, 18, 19, 21, 22, 25, 26, 27, 29, 30),
    twins={16: 13, 20: 19, 23: 22, 24: 13, 28: 27, 31: 30},
    components_s2=((0, 1), (2, 3), (4, 5), (6, 7), (8, 9), (10, 11), (12, 13), (14, 15, 16),
                   (17, 18), (19, 20, 21)),
    components_s3=((0, 1, 2, 3), (4, 5, 6, 7), (8, 9, 10, 11), (12, 13, 14, 15, 16),
                   (17, 18, 19, 20, 21)),
    s3_to_s2=((0, 1), (2, 3), (4, 5), (6, 7), (8, 9)),
    values_per_frame=99,
    root_motion="per_frame",
    feet=[3, 4, 8, 9],
    hips=(1, 6),
    # the 17 keypoints of 3D pose estimators (VideoPose3D, MotionBERT, MMPose's lifters): hip, right hip, knee,
    # foot, left hip, knee, foot, spine, thorax, neck/nose, head, left shoulder, elbow, wrist, right shoulder,
    # elbow, wrist
    keypoint_layouts={"h36m17": (0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27)},
)

_CMU_OFFSETS_UNITS = [
    (0, 0, 0), (0, 0, 0), (1.65674, -1.80282, 0.62477), (2.5972, -7.13576, 0), (2.49236, -6.8477, 0),
    (0.19704, -0.54136, 2.14581), (0, 0, 1.11249), (0, 0, 0), (-1.6107, -1.80282, 0.62476),
    (-2.59502, -7.12977, 0), (-2.4678, -6.78024, 0), (-0.23024, -0.63258, 2.13368), (0, 0, 1.11569),
    (0, 0, 0), (0.01961, 2.0545, -0.14112), (0.01021, 2.06436, -0.05921), (0, 0, 0),
    (0.00713, 1.56711, 0.14968), (0.03429, 1.56041, -0.10006), (0.01305, 1.6256, -0.05265), (0, 0, 0),
    (3.54205, 0.90436, -0.17364), (4.86513, 0, 0), (3.35554, 0, 0), (0, 0, 0), (0.66117, 0, 0),
    (0.53306, 0, 0), (0, 0, 0), (0.5412, 0, 0.5412), (0, 0, 0), (-3.49802, 0.75994, -0.32616),
    (-5.02649, 0, 0), (-3.36431, 0, 0), (0, 0, 0), (-0.73041, 0, 0), (-0.58887, 0, 0), (0, 0, 0),
    (-0.59786, 0, 0.59786),
]

CMU = Skeleton(
    name="cmu",
    joint_names=(
        "root", "left_hip_root", "left_hip", "left_knee", "left_ankle", "left_toe", "left_toe_end",
        "right_hip_root", "right_hip", "right_knee", "right_ankle", "right_toe", "right_toe_end",
        "lower_back", "spine", "thorax", "neck_root", "neck", "upper_neck", "head",
        "left_clavicle_root", "left_shoulder", "left_elbow", "left_wrist", "left_hand_root",
        "left_hand", "left_fingers", "left_thumb_root", "left_thumb", "right_clavicle_root",
        "right_shoulder", "right_elbow", "right_wrist", "right_hand_root", "right_hand",
        "right_fingers", "right_thumb_root", "right_thumb",
    ),
    parents=(-1, 0, 1, 2, 3, 4, 5, 0, 7, 8, 9, 10, 11, 0, 13, 14, 15, 16, 17, 18, 15, 20, 21, 22,
             23, 24, 25, 23, 27, 15, 29, 30, 31, 32, 33, 34, 32, 36),
    offsets_mm=70.0 * np.array(_CMU_OFFSETS_UNITS, dtype=float),
    used_joints=(3, 4, 5, 6, 9, 10, 11, 12, 14, 15, 17, 18, 19, 21, 22, 23, 25, 26, 28, 30, 31,
                 32, 34, 35, 37),
    twins={16: 15, 20: 15, 29: 15, 24: 23, 27: 23, 33: 32, 36: 32},
    components_s2=((0, 1), (2, 3), (4, 5), (6, 7), (8, 9), (10, 11, 12), (13, 14), (15, 16, 17, 18),
                   (19, 20), (21, 22, 23, 24)),
    components_s3=((0, 1, 2, 3), (4, 5, 6, 7), (8, 9, 10, 11, 12), (13, 14, 15, 16, 17, 18),
                   (19, 20, 21, 22, 23, 24)),
    s3_to_s2=((0, 1), (2, 3), (4, 5), (6, 7), (8, 9)),
    values_per_frame=117,
    hips=(8, 2),
)

SKELETONS: dict[str, Skeleton] = {s.name: s for s in (H36M, CMU)}
for _skeleton in SKELETONS.values():
    _components_cover(_skeleton)


def get_skeleton(name: str) -> Skeleton:
    try:
        return SKELETONS[name]
    except KeyError:
        raise ValueError(f"unknown skeleton {name!r}; known: {sorted(SKELETONS)}") from None


@dataclass(frozen=True)
class AngleNodes:
    """An angle model's nodes: the exp-map dimensions that move in the training data (the others are constant),
    with the joints they rotate grouped into s2/s3 components like the positions' components."""

    joints: tuple[int, ...]  # full-tree joints with a moving rotation
    dims: tuple[int, ...]  # exp-map row columns (3 + 3 * joint + axis) that move, in node order
    components_s2: tuple[tuple[int, ...], ...]  # positions in `joints`
    components_s3: tuple[tuple[int, ...], ...]

    def component_nodes(self, components: tuple[tuple[int, ...], ...]) -> list[list[int]]:
        """Each component's node indices: the dims of its joints."""
        joint_of_node = [(d - 3) // 3 for d in self.dims]
        return [[n for n, joint in enumerate(joint_of_node) if joint in {self.joints[m] for m in members}]
                for members in components]


# Human3.6M: the 48 moving dims of 20 joints ("20 joints with non-zero angles", Zhou et al.), measured as
# std >= 1e-4 over S1, S6, S7, S8 and S9 with the global dims zeroed, as LTD and MGCN's code select them.
ANGLE_NODES = {
    "h36m": AngleNodes(
        joints=(1, 2, 3, 4, 6, 7, 8, 9, 11, 12, 13, 14, 16, 17, 18, 19, 24, 25, 26, 27),
        dims=(6, 7, 8, 9, 12, 13, 14, 15, 21, 22, 23, 24, 27, 28, 29, 30, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45,
              46, 47, 51, 52, 53, 54, 55, 56, 57, 60, 61, 62, 75, 76, 77, 78, 79, 80, 81, 84, 85, 86),
        # right leg, left leg, spine to head, left arm, right arm: two joints each at s2, four at s3
        components_s2=((0, 1), (2, 3), (4, 5), (6, 7), (8, 9), (10, 11), (12, 13), (14, 15), (16, 17), (18, 19)),
        components_s3=((0, 1, 2, 3), (4, 5, 6, 7), (8, 9, 10, 11), (12, 13, 14, 15), (16, 17, 18, 19)),
    ),
    # CMU: the 64 moving dims of 26 joints, measured the same way over the training files
    "cmu": AngleNodes(
        joints=(2, 3, 4, 5, 8, 9, 10, 11, 13, 14, 15, 16, 17, 18, 21, 22, 23, 24, 25, 27, 30, 31, 32, 33, 34, 36),
        dims=(9, 10, 11, 12, 13, 15, 16, 17, 18, 19, 27, 28, 29, 30, 31, 33, 34, 35, 36, 37, 42, 43, 44, 45, 46, 47,
              48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 66, 67, 68, 70, 71, 72, 75, 76, 77, 80, 84, 85, 86, 93,
              94, 95, 97, 98, 99, 102, 103, 104, 107, 111, 112, 113),
        # left leg, right leg, back to neck, left arm, right arm
        components_s2=((0, 1), (2, 3), (4, 5), (6, 7), (8, 9, 10), (11, 12, 13), (14, 15), (16, 17, 18, 19),
                       (20, 21), (22, 23, 24, 25)),
        components_s3=((0, 1, 2, 3), (4, 5, 6, 7), (8, 9, 10, 11, 12, 13), (14, 15, 16, 17, 18, 19),
                       (20, 21, 22, 23, 24, 25)),
    ),
}


def get_angle_nodes(name: str) -> AngleNodes:
    try:
        return ANGLE_NODES[name]
    except KeyError:
        raise ValueError(f"no angle nodes for skeleton {name!r} yet; known: {sorted(ANGLE_NODES)}") from None
