"""Model cards and onnxruntime sessions: loaded, validated and warmed up once at start-up."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime

from service.errors import UnknownModel, UnsupportedHorizon
from service.settings import Settings
from service.uncertainty import Calibration

log = logging.getLogger(__name__)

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
    def from_card(cls, angles: dict) -> "CardAngles":
        limit = angles.get("max_rotation_rad")
        result = cls(tuple(int(d) for d in angles["dims"]), np.asarray(angles["fixed_row"], np.float64),
                     None if limit is None else float(limit))
        if not result.dims or max(result.dims) >= result.values_per_frame or min(result.dims) < 6:
            raise ValueError("angle dims must be non-global columns of the exp-map row")
        return result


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
    hips: tuple[int, int]  # (left, right) full-tree joints whose direction gives the heading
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
    passes: int = 1  # network passes a window (mirror averaging, ensembles): a default is a one-pass model

    @property
    def joints(self) -> int:
        return len(self.joint_names)

    @property
    def nodes(self) -> int:
        """Values per pose the network sees: joint coordinates, or an angle model's moving exp-map dimensions."""
        return len(self.angles.dims) if self.angles else 3 * self.joints

    @classmethod
    def from_json(cls, text: str, source: Path) -> "ModelCard":
        try:
            card = json.loads(text)
        except ValueError as error:
            raise ModelLoadError(f"{source}: invalid model card: {error}") from None
        return cls.from_dict(card, source)

    @classmethod
    def from_dict(cls, card: dict, source: Path) -> "ModelCard":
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
                offsets_mm=(np.asarray(skeleton["offsets_mm"], np.float64).reshape(-1, 3)
                            if "offsets_mm" in skeleton else None),
                representation=str(card.get("representation", "positions")),
                angles=CardAngles.from_card(card["angles"]) if card.get("angles") else None,
                mirror_average=bool(card.get("mirror_average", False)),
                passes=int(card.get("passes", 2 if card.get("mirror_average") else 1)),
            )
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


def session_options(threads: int, allow_spinning: bool) -> onnxruntime.SessionOptions:
    """How the service runs every model (the predictor benchmark runs them the same way)."""
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
    return options


class LoadedModel:
    """One ONNX model ready to predict batches; onnxruntime's run() is safe to call from many threads."""

    def __init__(self, path: Path, settings: Settings) -> None:
        options = session_options(settings.threads, settings.allow_spinning)
        try:
            self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own exception types for corrupt files
            raise ModelLoadError(f"{path}: not a loadable ONNX model ({type(error).__name__}: {error})") from None
        metadata = self.session.get_modelmeta().custom_metadata_map
        if "card" not in metadata:
            raise ModelLoadError(f"{path}: no model card in the file's metadata_props")
        self.card = ModelCard.from_json(metadata["card"], path)
        self.path = path
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if [i.name for i in inputs] != ["poses"] or [o.name for o in outputs] != ["future"]:
            raise ModelLoadError(f"{path}: expected input 'poses' and output 'future'")
        self.warm_up()

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """(batch, input_frames, nodes) float32 -> (batch, horizon, nodes) float32, in the card's units."""
        return self.session.run(None, {"poses": windows})[0]

    def warm_up(self) -> None:
        """Runs every batch size class once so the first real request pays no allocation cost."""
        nodes = self.card.nodes
        for batch in (1, 8, 32):
            future = self.predict(np.zeros((batch, self.card.input_frames, nodes), np.float32))
            if future.shape != (batch, self.card.horizon, nodes) or not np.isfinite(future).all():
                raise ModelLoadError(f"{self.path}: warm-up gave output of shape {future.shape}, "
                                     f"expected (batch, {self.card.horizon}, {nodes}) and finite")


class ModelRegistry:
    """Every model of a folder, by name, with a default per horizon."""

    def __init__(self, models: list[LoadedModel]) -> None:
        self.models = {m.card.name: m for m in models}
        self._defaults: dict[int, LoadedModel] = {}
        # the default for a horizon: a one-pass Human3.6M position model, what the stream capacity is sized for
        # (angle models, and mirror-averaged or ensemble ones at several passes a window, are asked for by name)
        for model in sorted(models, key=lambda m: (m.card.representation != "positions", m.card.passes,
                                                   m.card.skeleton != "h36m", m.card.name)):
            self._defaults.setdefault(model.card.horizon, model)

    @classmethod
    def load(cls, settings: Settings) -> "ModelRegistry":
        folder = settings.models_dir
        paths = sorted(Path(folder).glob("*.onnx"))
        if not paths:
            raise ModelLoadError(f"{folder}: no *.onnx models in the models folder")
        models = [LoadedModel(path, settings) for path in paths]
        names = [m.card.name for m in models]
        if len(set(names)) != len(names):
            raise ModelLoadError(f"{folder}: two model files declare the same model name")
        for model in models:
            log.info("loaded model", extra={"model": model.card.name, "path": str(model.path)})
        return cls(models)

    def resolve(self, name: str | None, horizon: int | None) -> LoadedModel:
        """The named model, or the default one for the horizon (a longer model serves a shorter horizon)."""
        if name is not None:
            if name not in self.models:
                raise UnknownModel(f"no model named {name!r}", {"models": sorted(self.models)})
            model = self.models[name]
            if horizon is not None and horizon > model.card.horizon:
                raise UnsupportedHorizon(f"model {name} predicts {model.card.horizon} frames, not {horizon}",
                                         {"horizons": self.horizons()})
            return model
        horizon = horizon or min(self._defaults)
        if horizon in self._defaults:
            return self._defaults[horizon]
        longer = [m for h, m in sorted(self._defaults.items()) if h > horizon]
        if not longer:
            raise UnsupportedHorizon(f"no model predicts {horizon} frames; available horizons: {self.horizons()}",
                                     {"horizons": self.horizons()})
        return longer[0]

    def horizons(self) -> list[int]:
        return sorted(self._defaults)
