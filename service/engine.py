"""The one path of a prediction for HTTP and websocket alike: client poses in, client frames out."""

from __future__ import annotations

import numpy as np

from service.batcher import MicroBatcher
from service.errors import InvalidPoses
from service.frames import PoseFormat, from_model_frame, to_model_frame
from service.metrics import METRICS
from service.redis_store import RedisSessionStore
from service.registry import LoadedModel, ModelRegistry
from service.sessions import MemorySessionStore
from service.settings import Settings


class Engine:
    """Models, their micro-batchers and the session store; every method raises domain errors only."""

    def __init__(self, settings: Settings, registry: ModelRegistry) -> None:
        self.settings = settings
        self.registry = registry
        self.batchers = {
            name: MicroBatcher(model, settings.max_batch, settings.max_queue, settings.inference_lanes)
            for name, model in registry.models.items()
        }
        # websocket streams keep their window here, in the process holding the connection; HTTP sessions
        # live in the configured store (the same one by default)
        self.streams = MemorySessionStore(settings.max_sessions, settings.session_ttl_s)
        self.sessions = self.streams if settings.session_store == "memory" else RedisSessionStore(
            settings.session_store, settings.max_sessions, settings.session_ttl_s)

    def start(self) -> None:
        for batcher in self.batchers.values():
            batcher.start()

    async def stop(self) -> None:
        for batcher in self.batchers.values():
            await batcher.stop()
        await self.sessions.shutdown()

    def resolve(self, name: str | None, horizon: int | None, fmt: PoseFormat) -> tuple[LoadedModel, int]:
        """The model for a request and the horizon it will answer; the pose format must fit the model."""
        model = self.registry.resolve(name, horizon)
        fmt.check(model.card)
        return model, horizon or model.card.horizon

    @staticmethod
    def poses_in(poses, fmt: PoseFormat, model: LoadedModel) -> tuple[np.ndarray, np.ndarray | None]:
        """Client poses (nested lists or an array) -> model-frame rows and world motion; bad input changes nothing."""
        try:
            array = np.asarray(poses, dtype=np.float64)
        except (ValueError, TypeError):
            raise InvalidPoses("poses must be a [frames][joints][3] array of numbers") from None
        return to_model_frame(array, fmt, model.card)

    async def forecast(self, model: LoadedModel, horizon: int, fmt: PoseFormat, windows: np.ndarray,
                       motions: list[np.ndarray | None]) -> list[np.ndarray]:
        """(n, input_frames, joints*3) model-frame windows -> n predictions in the client's format."""
        future = await self.batchers[model.card.name].predict(windows)
        METRICS.predictions.labels(model=model.card.name).inc(len(windows))
        return [from_model_frame(f[:horizon], fmt, model.card, m) for f, m in zip(future, motions)]

    async def predict_poses(self, model: LoadedModel, horizon: int, fmt: PoseFormat,
                            windows_poses: list) -> list[np.ndarray]:
        """Whole windows of client poses -> their predictions in the client's format (one model call)."""
        rows, motions = [], []
        for poses in windows_poses:
            window, motion = self.poses_in(poses, fmt, model)
            if len(window) != model.card.input_frames:
                raise InvalidPoses(f"a window is exactly {model.card.input_frames} poses, got {len(window)}")
            rows.append(window)
            motions.append(motion)
        return await self.forecast(model, horizon, fmt, np.stack(rows), motions)
