"""The model card: what an exported model declares about itself (skeleton, frames, units, calibration).

Both sides read it: export writes it into the ONNX file's metadata, the service validates it at load.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from service.core.uncertainty import Calibration

CARD_FORMAT = "mgcn-onnx/1"
REPRESENTATION_UNITS = {"positions": "mm", "expmap": "rad"}
WINDOW_POSES = 10  # the API's window (schemas.Window); a model observing another count cannot be served


class ModelLoadError(RuntimeError):
    """A model file that cannot serve; the message names the file and what is wrong."""


@dataclass(frozen=True)
class CardAngles:
    """Which exp-map row columns an angle model predicts; every other column holds `fixed_row`'s value (the
    training data keeps them constant, the global translation and rotation included: zero)."""

    dims: tuple[int, ...]
    fixed_row: np.ndarray  # (values_per_frame,)
    max_rotation_rad: float | None  # exp-maps longer than this are not poses of the model's data

    @property
    def values_per_frame(self) -> int:
        return len(self.fixed_row)

    @classmethod
    def from_card(cls, angles: dict) -> CardAngles:
        limit = angles.get("max_rotation_rad")
        result = cls(tuple(int(d) for d in angles["dims"]), np.asarray(angles["fixed_row"], np.float64),
                     None if limit is None else float(limit))
        if not result.dims or max(result.dims) >= result.values_per_frame or min(result.dims) < 6:
            raise ValueError("angle dims must be non-global columns of the exp-map row")
        return result


@dataclass(frozen=True)
class KeypointLayout:
    """A subset of the full tree that other tools produce (the 17 keypoints of 3D pose estimators). A pose in it
    lacks some of the model's joints (toes, hands); a linear map from the joints it has, fitted on the model's
    training subjects, fills them in. The forecast of the keypoints hardly depends on the filled-in joints."""

    joints: tuple[int, ...]  # full-tree joints, in the layout's order (the root first, the hips among them)
    present: tuple[int, ...]  # positions in the model's joints that the layout has ...
    imputed: tuple[int, ...]  # ... and those it lacks
    weights: np.ndarray  # (3 * len(present) + 1, 3 * len(imputed)): present coordinates and 1 -> imputed ones
    bones: tuple[tuple[int, int], ...]  # (child, parent) positions in `joints` that are one bone of the tree
    bone_mm: np.ndarray  # those bones' lengths in the model's skeleton

    @classmethod
    def from_card(cls, block: dict, used_joints: tuple[int, ...], parents: tuple[int, ...],
                  offsets_mm: np.ndarray, hips: tuple[int, int]) -> KeypointLayout:
        joints = tuple(int(j) for j in block["joints"])
        imputed_joints = [int(j) for j in block["imputed"]]
        if set(imputed_joints) != set(used_joints) - set(joints):
            raise ValueError("a keypoint layout's imputed joints are the model's joints it lacks")
        if joints[0] != 0 or not set(hips) <= set(joints):
            raise ValueError("a keypoint layout holds the root, first, and the hips (the world frame needs them)")
        present = tuple(i for i, j in enumerate(used_joints) if j in joints)
        weights = np.asarray(block["weights"], np.float64)
        if weights.shape != (3 * len(present) + 1, 3 * len(imputed_joints)):
            raise ValueError(f"keypoint weights of shape {weights.shape}")
        position = {j: i for i, j in enumerate(joints)}
        length = np.linalg.norm(offsets_mm, axis=1)
        bones = tuple((i, position[parents[j]]) for i, j in enumerate(joints)
                      if parents[j] in position and length[j] > 1.0)
        return cls(joints, present, tuple(used_joints.index(j) for j in imputed_joints), weights, bones,
                   np.array([length[joints[child]] for child, _ in bones]))

    def fill(self, rows: np.ndarray) -> None:
        """(n, model joints, 3) model-frame poses: the imputed joints set from the present ones, in place."""
        present = rows[:, list(self.present)].reshape(len(rows), -1)
        filled = np.concatenate([present, np.ones((len(rows), 1))], axis=1) @ self.weights
        rows[:, list(self.imputed)] = filled.reshape(len(rows), len(self.imputed), 3)

    def bone_ratio(self, poses_mm: np.ndarray) -> float:
        """Median over frames and bones of a pose's bone lengths over the skeleton's: about 1 for a person in
        the right units, 1000 for millimetres sent as metres."""
        children, parents = (list(side) for side in zip(*self.bones))
        lengths = np.linalg.norm(poses_mm[:, children] - poses_mm[:, parents], axis=-1)
        return float(np.median(lengths / self.bone_mm))


@dataclass(frozen=True)
class ModelCard:
    name: str
    skeleton: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    used_joints: tuple[int, ...]  # positions of the model's joints in the full tree
    full_tree_joints: int
    twins: dict[int, int]
    constant_joints_mm: dict[int, tuple[float, float, float]]  # root-relative, fixed in the model frame
    hips: tuple[int, int]  # (right, left) full-tree joints whose direction gives the heading
    input_frames: int
    horizon: int
    fps: int
    units: str
    dataset: str
    preset: str
    validation: dict | None  # accuracy on the validation split, as export measured it
    calibration: Calibration | None  # conformal radii for "uncertainty" requests; None: not calibrated
    full_tree_parents: tuple[int, ...]
    offsets_mm: np.ndarray | None  # (full_tree_joints, 3) bone offsets: angle models' forward kinematics
    representation: str = "positions"  # "positions" (mm) or "expmap" (joint angles, rad)
    angles: CardAngles | None = None  # an expmap model's nodes
    mirror_average: bool = False  # the forecast averaged with the mirrored forecast of the mirrored poses
    passes: int = 1  # network passes a window (mirror averaging, ensembles): a default is a one-pass model ...
    joined_from: str | None = None  # ... or a joined forecast: the shorter network whose frames open it
    keypoint_layouts: dict[str, KeypointLayout] = field(default_factory=dict)  # position models' other layouts
    pose_frame: str = "model"  # the frame it trained in: "model", or "upright" (tilt kept: world-frame requests)
    untrained_actions: tuple[str, ...] = ()  # the dataset's actions with no training file: motion it never saw
    full_tree_names: tuple[str, ...] = ()

    @property
    def joints(self) -> int:
        return len(self.joint_names)

    @property
    def nodes(self) -> int:
        """Values per pose the network sees: joint coordinates, or an angle model's moving exp-map dimensions."""
        return len(self.angles.dims) if self.angles else 3 * self.joints

    @property
    def expmap(self) -> CardAngles:
        """An angle model's exp-map dimensions (from_dict checked that an expmap card has them)."""
        if self.angles is None:
            raise ValueError(f"model {self.name} predicts positions: it has no exp-map dimensions")
        return self.angles

    @property
    def bone_offsets_mm(self) -> np.ndarray:
        """(full_tree_joints, 3) bone offsets for forward kinematics (from_dict checked that an expmap card has
        them)."""
        if self.offsets_mm is None:
            raise ValueError(f"model {self.name} has no bone offsets: it predicts positions")
        return self.offsets_mm

    @classmethod
    def from_json(cls, text: str, source: Path) -> ModelCard:
        try:
            card = json.loads(text)
        except ValueError as error:
            raise ModelLoadError(f"{source}: invalid model card: {error}") from None
        return cls.from_dict(card, source)

    @classmethod
    def from_dict(cls, card: dict, source: Path) -> ModelCard:
        """A card from its parsed JSON (for a caller that also reads fields the service does not keep)."""
        try:
            if card.get("format") != CARD_FORMAT:
                raise ValueError(f"card format {card.get('format')!r}, expected {CARD_FORMAT!r}")
            skeleton = card["skeleton"]
            result = cls(
                name=str(card["name"]), skeleton=str(skeleton["name"]),
                joint_names=tuple(skeleton["joint_names"]), parents=tuple(int(p) for p in skeleton["parents"]),
                used_joints=tuple(int(j) for j in skeleton["used_joints"]),
                full_tree_joints=int(skeleton["full_tree_joints"]),
                twins={int(k): int(v) for k, v in skeleton["twins"].items()},
                constant_joints_mm={int(k): tuple(v) for k, v in skeleton["constant_joints_mm"].items()},
                hips=(int(skeleton["hips"][0]), int(skeleton["hips"][1])),
                input_frames=int(card["input_frames"]), horizon=int(card["horizon"]), fps=int(card["fps"]),
                units=str(card["units"]), dataset=str(card["dataset"]), preset=str(card["preset"]),
                validation=card.get("validation"),
                calibration=Calibration.from_card(card["calibration"]) if card.get("calibration") else None,
                full_tree_parents=tuple(int(p) for p in skeleton["full_tree_parents"]),
                full_tree_names=tuple(str(n) for n in skeleton.get("full_tree_names", ())),
                offsets_mm=(np.asarray(skeleton["offsets_mm"], np.float64).reshape(-1, 3)
                            if "offsets_mm" in skeleton else None),
                representation=str(card.get("representation", "positions")),
                angles=CardAngles.from_card(card["angles"]) if card.get("angles") else None,
                mirror_average=bool(card.get("mirror_average", False)),
                passes=int(card.get("passes", 2 if card.get("mirror_average") else 1)),
                joined_from=str(card["joined"]["first_frames"]["checkpoint"]) if card.get("joined") else None,
                pose_frame=str(card.get("pose_frame", "model")),
                untrained_actions=tuple(str(a) for a in card.get("training", {}).get("data", {})
                                        .get("actions_without_files", ())),
            )
            if result.pose_frame not in ("model", "upright"):
                raise ValueError(f"pose_frame {result.pose_frame!r}, expected 'model' or 'upright'")
            if skeleton.get("keypoint_layouts"):
                used = result.used_joints
                if result.representation != "positions":
                    raise ValueError("keypoint layouts are for position models")
                layouts = {str(name): KeypointLayout.from_card(block, used, result.full_tree_parents,
                                                               np.asarray(skeleton["offsets_mm"]).reshape(-1, 3),
                                                               result.hips)
                           for name, block in skeleton["keypoint_layouts"].items()}
                result = replace(result, keypoint_layouts=layouts)
        except (KeyError, TypeError, ValueError) as error:
            raise ModelLoadError(f"{source}: invalid model card: {error}") from None
        consistent = (
            result.units == REPRESENTATION_UNITS.get(result.representation)
            and (result.angles is not None) == (result.representation == "expmap")
            and len(result.parents) == result.joints == len(result.used_joints)
            and len(result.full_tree_parents) == result.full_tree_joints
            and (result.angles is None or (result.angles.values_per_frame == 3 + 3 * result.full_tree_joints
                                           and result.offsets_mm is not None
                                           and len(result.offsets_mm) == result.full_tree_joints)))
        if not consistent:
            raise ModelLoadError(f"{source}: inconsistent model card (representation, units, joints or parents)")
        if result.input_frames != WINDOW_POSES:
            raise ModelLoadError(f"{source}: the model observes {result.input_frames} poses; the API sends "
                                 f"windows of {WINDOW_POSES}")
        return result
