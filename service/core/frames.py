"""Units, joint layouts and the world frame: client poses <-> the model's root-relative mm frame."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, cast, get_args

import numpy as np

from service.core.card import KeypointLayout, ModelCard
from service.core.errors import InvalidPoses

Units = Literal["mm", "m"]
Layout = Literal["model", "h36m32", "cmu38", "h36m17", "h36m_expmap", "cmu_expmap"]
Frame = Literal["model", "world"]
Output = Literal["native", "positions", "both"]
Up = Literal["y", "z"]  # the world frame's vertical axis: y (Human3.6M, graphics) or z (ROS REP 103)
FULL_LAYOUTS = {"h36m32": "h36m", "cmu38": "cmu"}  # position models' full trees
ANGLE_LAYOUTS = {"h36m_expmap": "h36m", "cmu_expmap": "cmu"}  # angle models' whole exp-map rows, as triplets
# a keypoint layout's poses (pose estimators' output) whose bones are this far from the skeleton's are in other units
BONE_RATIO_RANGE = (0.4, 2.5)
MM_PER = {"mm": 1.0, "m": 1000.0}
MAX_MODEL_FRAME_MM = 1.0e4  # a root-relative joint 10 m away is not a human pose
MAX_WORLD_MM = 1.0e7
# z-up right-handed (x forward, y left, z up) -> y-up right-handed: the same rotation for points and back (.T)
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class PoseFormat:
    units: Units = "mm"
    layout: Layout = "model"
    frame: Frame = "model"
    output: Output = "native"  # angle models: "positions" or "both" adds forward kinematics
    up: Up = "y"  # world-frame poses: which axis is vertical

    @classmethod
    def parse(cls, units: str, layout: str, frame: str, output: str, up: str = "y") -> PoseFormat:
        """A format from plain strings (a session stored in Redis), each checked against its choices."""
        for value, choices in ((units, Units), (layout, Layout), (frame, Frame), (output, Output), (up, Up)):
            if value not in get_args(choices):
                raise ValueError(f"{value!r} is not one of {get_args(choices)}")
        return cls(cast(Units, units), cast(Layout, layout), cast(Frame, frame), cast(Output, output),
                   cast(Up, up))

    def check(self, card: ModelCard) -> None:
        angles = card.representation == "expmap"
        if self.layout not in layouts_of(card):
            raise InvalidPoses(f"layout {self.layout} does not fit model {card.name} ({card.skeleton} skeleton, "
                               f"{card.representation}); layouts: {layouts_of(card)}")
        if self.frame == "world" and (angles or self.layout == "model"):
            raise InvalidPoses("frame 'world' needs a position model and a layout with the root and hips, e.g. "
                               "h36m32 or h36m17")
        if self.up != "y" and self.frame != "world":
            raise InvalidPoses("up 'z' is for world-frame poses (frame 'world'); model-frame poses are y-up")
        if self.output == "both" and not angles:
            raise InvalidPoses(f"output 'both' is for angle models; {card.name} predicts positions")

    def joints_in(self, card: ModelCard) -> int:
        """Joints (triplets) of a pose in this layout: answers in angles come in the same layout."""
        if self.layout == "model":
            return card.joints
        if self.layout in card.keypoint_layouts:
            return len(card.keypoint_layouts[self.layout].joints)
        return card.expmap.values_per_frame // 3 if self.layout in ANGLE_LAYOUTS else card.full_tree_joints

    def frames_units(self, card: ModelCard) -> str:
        """Units of an answer's frames: an angle model's exp-maps are radians; positions are in `units`."""
        return "rad" if card.representation == "expmap" and self.output != "positions" else self.units

    def positions_shape(self, card: ModelCard, horizon: int) -> list[int] | None:
        """Shape of an angle model's forward-kinematics positions in an answer; None where there are none."""
        if card.representation != "expmap" or self.output == "native":
            return None
        return [horizon, card.full_tree_joints, 3]


def layouts_of(card: ModelCard) -> list[str]:
    """The layouts a model's poses may come in: its own joints, its full tree, and its keypoint layouts."""
    whole = ANGLE_LAYOUTS if card.representation == "expmap" else FULL_LAYOUTS
    return ["model", *(name for name, skeleton in whole.items() if skeleton == card.skeleton),
            *card.keypoint_layouts]


def layout_joints(card: ModelCard, layout: str) -> list[str]:
    """A layout's joints in their order, by name (an angle layout's first triplet is the root's translation)."""
    names = list(card.full_tree_names) or [str(j) for j in range(card.full_tree_joints)]
    if layout == "model":
        return list(card.joint_names)
    if layout in card.keypoint_layouts:
        return [names[j] for j in card.keypoint_layouts[layout].joints]
    return ["root_translation", *names] if layout in ANGLE_LAYOUTS else names


def _rot_y(heading: np.ndarray) -> np.ndarray:
    """(n,) angles -> (n, 3, 3) rotations about the vertical (y) axis, column-vector convention."""
    c, s = np.cos(heading), np.sin(heading)
    zero, one = np.zeros_like(c), np.ones_like(c)
    return np.stack([c, zero, s, zero, one, zero, -s, zero, c], axis=-1).reshape(-1, 3, 3)


def wrapped(angle: np.ndarray) -> np.ndarray:
    """Angles in [-pi, pi)."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def relative_path(motion: np.ndarray, last: int) -> np.ndarray:
    """(n, frames, 4) root xyz (mm) + heading (rad) of windows -> the same relative to each window's frame
    `last`: the translation since then in that frame's heading, and the heading's change. What a root-path
    model sees and predicts: the same path wherever and whichever way the person walks."""
    reference = motion[:, last:last + 1]
    turn = _rot_y(reference[:, 0, 3])  # p @ R(h) == R(-h) p: into the reference heading
    translation = np.einsum("nfc,ncd->nfd", motion[..., :3] - reference[..., :3], turn)
    return np.concatenate([translation, wrapped(motion[..., 3:] - reference[..., 3:])], axis=-1)


def constant_velocity_path(observed_motion: np.ndarray, frames: int) -> np.ndarray:
    """(n, >=2, 4) observed root motion -> (n, frames, 4) future root motion continuing its last step."""
    last = observed_motion[:, -1]
    step = last - observed_motion[:, -2] if observed_motion.shape[1] > 1 else np.zeros_like(last)
    step[:, 3] = wrapped(step[:, 3])
    return last[:, None] + np.arange(1, frames + 1)[None, :, None] * step[:, None]


def absolute_path(relative: np.ndarray, last_motion: np.ndarray) -> np.ndarray:
    """relative_path's inverse for a forecast: (n, frames, 4) relative to the last observed frame's (n, 4)
    root xyz and heading -> (n, frames, 4) root xyz and heading in the world."""
    turn = _rot_y(last_motion[:, 3])
    translation = np.einsum("nfd,ncd->nfc", relative[..., :3], turn) + last_motion[:, None, :3]
    return np.concatenate([translation, last_motion[:, None, 3:] + relative[..., 3:]], axis=-1)


def shape_text(shape: tuple[int, ...]) -> str:
    """An array shape as the API writes shapes: (10, 22, 3) -> "[10][22][3]"; a single number: "a number"."""
    return "".join(f"[{n}]" for n in shape) or "a number"


def check_finite(poses: np.ndarray) -> None:
    if not np.isfinite(poses).all():
        raise InvalidPoses("poses contain NaN or infinite values")


def check_values(poses: np.ndarray, limit_mm: float) -> None:
    """Finite, and no coordinate beyond `limit_mm`; bad input raises InvalidPoses. One reduction for both on
    the per-pose path: NaN fails the comparison too, and only a failure looks closer."""
    if poses.size and not np.abs(poses).max() <= limit_mm:
        check_finite(poses)
        raise InvalidPoses(f"poses contain coordinates beyond {limit_mm:g} mm")


def to_model_frame(poses: np.ndarray, fmt: PoseFormat, card: ModelCard) -> tuple[np.ndarray, np.ndarray | None]:
    """(n, joints_in, 3) client poses -> ((n, joints*3) float32 model-frame mm, (n, 4) world motion or None).

    World frame: each frame's root translation and heading (the hips' direction about the vertical
    axis) are removed, as the training data removed the global motion; z-up poses are first turned y-up.
    """
    expected = fmt.joints_in(card)
    if poses.ndim != 3 or poses.shape[1:] != (expected, 3):
        got = f"{poses.shape[1]} joints, " if poses.ndim == 3 and poses.shape[2] == 3 else ""
        raise InvalidPoses(f"expected poses of shape [frames][{expected}][3] ({expected} joints x 3 for layout "
                           f"{fmt.layout}), got {got}shape {shape_text(poses.shape)}")
    mm = np.asarray(poses, dtype=np.float64)  # client_poses' array as it is: nothing below writes into it
    if fmt.units != "mm":
        mm = mm * MM_PER[fmt.units]
    check_values(mm, MAX_WORLD_MM if fmt.frame == "world" else MAX_MODEL_FRAME_MM)
    keypoints = card.keypoint_layouts.get(fmt.layout)
    if keypoints is not None:
        check_bones(mm, keypoints, fmt.units)
        full = np.repeat(mm[:, :1], card.full_tree_joints, axis=1)  # joints it lacks at the root, filled in below
        full[:, list(keypoints.joints)] = mm
        mm = full
    motion = None
    if fmt.frame == "world":
        if fmt.up == "z":
            mm = mm @ Z_UP_TO_Y_UP.T
        mm, motion = upright(mm, card.hips)
        check_values(mm, MAX_MODEL_FRAME_MM)
    if fmt.layout != "model":
        mm = mm[:, list(card.used_joints)]
    if keypoints is not None:
        keypoints.fill(mm)
    return mm.reshape(len(mm), -1).astype(np.float32), motion


def upright(world_mm: np.ndarray, hips: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(n, full tree, 3) y-up world poses -> (each frame with its root translation and heading removed, the body's
    tilt kept; (n, 4) root xyz and heading), heading being the direction of the hips (a to b) about y."""
    root = world_mm[:, 0]
    across = world_mm[:, hips[1]] - world_mm[:, hips[0]]
    heading = np.arctan2(-across[:, 2], across[:, 0])
    poses = np.einsum("njc,ncd->njd", world_mm - root[:, None], _rot_y(heading))  # p @ R(h) == R(-h) p
    return poses, np.concatenate([root, heading[:, None]], axis=1)


def check_bones(mm: np.ndarray, keypoints: KeypointLayout, units: str) -> None:
    """A pose estimator's keypoints in other units than the request says (mm sent as m, or m as mm) are a 422."""
    ratio = keypoints.bone_ratio(mm)
    low, high = BONE_RATIO_RANGE
    if not low <= ratio <= high:
        raise InvalidPoses(f"read in '{units}', the poses' bones are {ratio:.3g} times as long as a person's "
                           f"(median over frames and bones; the model's skeleton has bones of "
                           f"{keypoints.bone_mm.min():.0f}-{keypoints.bone_mm.max():.0f} mm): are the poses in "
                           f"other units than '{units}'?")


def radius_to_client(radius: np.ndarray, fmt: PoseFormat, card: ModelCard, full_tree: bool = False) -> np.ndarray:
    """(T, joints) radii in mm -> (T, joints_out) in the client's units and layout. Model-frame radii of the
    model's joints are spread over the full tree where asked: joints the model does not predict are exact in the
    model frame (radius 0), twins take their twin's radius. World-frame radii come over the full tree already."""
    if fmt.layout != "model" and not full_tree:
        full = np.zeros((len(radius), card.full_tree_joints))
        full[:, list(card.used_joints)] = radius
        for joint, twin in card.twins.items():
            full[:, joint] = full[:, twin]
        radius = full
    if fmt.layout in card.keypoint_layouts:
        radius = radius[:, list(card.keypoint_layouts[fmt.layout].joints)]
    return np.ascontiguousarray(radius / MM_PER[fmt.units], dtype=np.float32)  # the JSON encoder needs C order


def from_model_frame(future: np.ndarray, fmt: PoseFormat, card: ModelCard,
                     motion: np.ndarray | None = None, root_path: np.ndarray | None = None) -> np.ndarray:
    """(T, joints*3) model-frame mm -> (T, joints_out, 3) in the client's units, layout and frame.

    World frame: each future frame's root translation and heading are `root_path`'s ((>=T, 4), world root xyz
    and heading: a root-path model's forecast), else they continue at the velocity of the last two observed
    frames of `motion`.
    """
    poses = future.reshape(len(future), card.joints, 3)
    if fmt.layout == fmt.frame == "model" and fmt.units == "mm":  # the model's own answer, as it is
        return np.ascontiguousarray(poses, dtype=np.float32)
    poses = poses.astype(np.float64)
    if fmt.layout != "model":
        full = np.zeros((len(poses), card.full_tree_joints, 3))
        for joint, position in card.constant_joints_mm.items():
            full[:, joint] = position
        full[:, list(card.used_joints)] = poses
        for joint, twin in card.twins.items():
            full[:, joint] = full[:, twin]
        poses = full
    if fmt.frame == "world":
        if motion is None or len(motion) < 1:
            raise InvalidPoses("world frame needs the observed root motion")
        path = constant_velocity_path(motion[None], len(poses))[0] if root_path is None else root_path[:len(poses)]
        poses = np.einsum("njc,ndc->njd", poses, _rot_y(path[:, 3])) + path[:, None, :3]
        if fmt.up == "z":
            poses = poses @ Z_UP_TO_Y_UP
    if fmt.layout in card.keypoint_layouts:
        poses = poses[:, list(card.keypoint_layouts[fmt.layout].joints)]
    return np.ascontiguousarray(poses / MM_PER[fmt.units], dtype=np.float32)  # the JSON encoder needs C order
