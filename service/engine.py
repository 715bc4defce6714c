"""The path of a prediction, shared by HTTP and websocket: validate, to model frame, batch, back."""

from __future__ import annotations

import numpy as np

from service.api.errors import ErrorCode, ServiceError
from service.batcher import InferenceFailed, MicroBatcher, Overloaded
from service.frames import PoseError, PoseFormat, from_model_frame, to_model_frame
from service.metrics import METRICS
from service.registry import LoadedModel, ModelRegistry
from service.sessions import SessionStore
from service.settings import Settings


class Engine:
    def __init__(self, settings: Settings, registry: ModelRegistry) -> None:
        self.settings = settings
        self.registry = registry
        self.batchers = {
            name: MicroBatcher(model, settings.max_batch, settings.max_wait_ms, settings.max_queue,
                               settings.inference_lanes)
            for name, model in registry.models.items()
        }
        self.sessions = SessionStore(settings.max_sessions, settings.session_ttl_s)

    def start(self) -> None:
        for batcher in self.batchers.values():
            batcher.start()

    async def stop(self) -> None:
        for batcher in self.batchers.values():
            await batcher.stop()

    def resolve(self, name: str | None, horizon: int | None, fmt: PoseFormat) -> tuple[LoadedModel, int]:
        try:
            model = self.registry.resolve(name, horizon)
        except KeyError:
            raise ServiceError(ErrorCode.unknown_model, f"no model named {name!r}",
                               {"models": sorted(self.registry.models)}) from None
        except ValueError as error:
            raise ServiceError(ErrorCode.unsupported_horizon, str(error),
                               {"horizons": self.registry.horizons()}) from None
        try:
            fmt.check(model.card)
        except PoseError as error:
            raise ServiceError(ErrorCode.invalid_poses, str(error)) from None
        return model, horizon or model.card.horizon

    @staticmethod
    def to_model_frame(poses, fmt: PoseFormat, model: LoadedModel) -> tuple[np.ndarray, np.ndarray | None]:
        """Client poses (nested lists or an array) -> model-frame rows; bad input raises, changing nothing."""
        try:
            array = np.asarray(poses, dtype=np.float64)
        except (ValueError, TypeError):
            raise ServiceError(ErrorCode.invalid_poses, "poses must be a [frames][joints][3] array of numbers") from None
        try:
            return to_model_frame(array, fmt, model.card)
        except PoseError as error:
            raise ServiceError(ErrorCode.invalid_poses, str(error)) from None

    async def predict(self, model: LoadedModel, windows: np.ndarray, horizon: int) -> np.ndarray:
        """(n, input_frames, joints*3) -> (n, horizon, joints*3), model frame, through the micro-batcher."""
        try:
            future = await self.batchers[model.card.name].predict(windows)
        except Overloaded as error:
            raise ServiceError(ErrorCode.overloaded, f"{error}; retry shortly") from None
        except InferenceFailed:
            raise ServiceError(ErrorCode.inference_failed, "the model failed on this input") from None
        METRICS.predictions.labels(model=model.card.name).inc(len(windows))
        return future[:, :horizon]

    @staticmethod
    def from_model_frame(future: np.ndarray, fmt: PoseFormat, model: LoadedModel,
                         motion: np.ndarray | None) -> np.ndarray:
        return from_model_frame(future, fmt, model.card, motion)

    def check_window(self, rows: np.ndarray, model: LoadedModel) -> None:
        frames = model.card.input_frames
        if len(rows) != frames:
            raise ServiceError(ErrorCode.invalid_poses, f"a window is exactly {frames} poses, got {len(rows)}")
