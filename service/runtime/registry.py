"""Model cards and onnxruntime sessions: loaded, validated and warmed up once at start-up."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import onnxruntime

from service.core.card import ModelCard, ModelLoadError
from service.core.errors import UnknownModel, UnsupportedHorizon
from service.core.onnx_options import open_model
from service.core.root_path import RootPathModel
from service.settings import Settings

log = logging.getLogger(__name__)


class LoadedModel:
    """One ONNX model ready to predict batches; onnxruntime's run() is safe to call from many threads."""

    def __init__(self, path: Path, session: onnxruntime.InferenceSession, card: dict) -> None:
        self.session = session
        self.card = ModelCard.from_dict(card, path)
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
    """Every model of a folder, by name, with a default per horizon, and the root-path models that place
    world-frame answers (one per skeleton)."""

    def __init__(self, models: list[LoadedModel], root_paths: list[RootPathModel] | None = None) -> None:
        self.models = {m.card.name: m for m in models}
        self.root_paths = {r.skeleton: r for r in root_paths or []}
        self._defaults: dict[int, LoadedModel] = {}
        # the default for a horizon: a Human3.6M position model, a joined forecast where there is one (a one-second
        # answer whose first 400 ms are the 10-frame network's, two passes), else one pass a window, what the stream
        # capacity is sized for (angle models, and mirror-averaged or ensemble ones at several passes a window, are
        # asked for by name); world-frame requests get an upright model (trained with the body's tilt) of the
        # default's skeleton where one serves the horizon, model-frame requests a model-frame one
        upright: dict[int, LoadedModel] = {}
        for model in sorted(models, key=lambda m: (m.card.representation != "positions", m.card.skeleton != "h36m",
                                                   m.card.joined_from is None, m.card.passes, m.card.name)):
            (upright if model.card.pose_frame == "upright" else self._defaults).setdefault(model.card.horizon, model)
        self._world_defaults = {h: m for h, m in upright.items()
                                if h in self._defaults and m.card.skeleton == self._defaults[h].card.skeleton}

    @classmethod
    def load(cls, settings: Settings) -> ModelRegistry:
        folder = settings.models_dir
        paths = sorted(Path(folder).glob("*.onnx"))
        if not paths:
            raise ModelLoadError(f"{folder}: no *.onnx models in the models folder")
        models, root_paths = [], []
        for path in paths:
            session, card = open_model(path, settings.threads, settings.allow_spinning)
            if card.get("kind") == "root_path":
                root_paths.append(RootPathModel(path, session, card))
            else:
                models.append(LoadedModel(path, session, card))
        if not models:
            raise ModelLoadError(f"{folder}: no pose models in the models folder")
        names = [m.card.name for m in models] + [r.name for r in root_paths]
        if len(set(names)) != len(names):
            raise ModelLoadError(f"{folder}: two model files declare the same model name")
        if len({r.skeleton for r in root_paths}) != len(root_paths):
            raise ModelLoadError(f"{folder}: two root-path models for one skeleton")
        for model in models:
            log.info("loaded model", extra={"model": model.card.name, "path": str(model.path)})
        for root_path in root_paths:
            log.info("loaded root-path model", extra={"model": root_path.name, "path": str(root_path.path)})
        return cls(models, root_paths)

    def root_path_for(self, card: ModelCard) -> RootPathModel | None:
        """The root-path model that places a pose model's world-frame answers, where one fits its joints."""
        root_path = self.root_paths.get(card.skeleton)
        return root_path if root_path is not None and root_path.nodes == card.nodes else None

    def resolve(self, name: str | None, horizon: int | None, world: bool = False) -> LoadedModel:
        """The named model, or the default one for the horizon (a longer model serves a shorter horizon); for a
        world-frame request the upright default of that horizon where there is one."""
        if name is not None:
            if name not in self.models:
                raise UnknownModel(f"no model named {name!r}", {"models": sorted(self.models)})
            model = self.models[name]
            if horizon is not None and horizon > model.card.horizon:
                raise UnsupportedHorizon(f"model {name} predicts {model.card.horizon} frames, not {horizon}",
                                         {"horizons": self.horizons_of(model)})
            return model
        horizon = horizon or min(self._defaults)
        if world and horizon in self._world_defaults:
            return self._world_defaults[horizon]
        if horizon in self._defaults:
            return self._defaults[horizon]
        longer = [m for h, m in sorted(self._defaults.items()) if h > horizon]
        if not longer:
            raise UnsupportedHorizon(f"no model predicts {horizon} frames; available horizons: {self.horizons()}",
                                     {"horizons": self.horizons()})
        return longer[0]

    def horizons(self) -> list[int]:
        """The horizons the service serves: those of its default models."""
        return sorted(self._defaults)

    def world_defaults(self) -> dict[int, str]:
        """Each horizon's default for world-frame requests."""
        return {h: self.resolve(None, h, world=True).card.name for h in self.horizons()}

    def horizons_of(self, model: LoadedModel) -> list[int]:
        """The horizons `model` serves: the service's horizons up to its own, and its own (a longer model
        answers a shorter horizon with the first frames of its forecast)."""
        return sorted({h for h in self.horizons() if h <= model.card.horizon} | {model.card.horizon})
