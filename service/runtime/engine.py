"""The one path of a prediction for HTTP and websocket alike: client poses in, client frames (and radii) out."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from service.core import angles
from service.core.card import ModelCard
from service.core.errors import InvalidPoses, UnsupportedUncertainty
from service.core.frames import PoseFormat, radius_to_client, to_model_frame
from service.core.online import OnlineRadii
from service.core.root_path import client_answers
from service.metrics import METRICS, REPORTED_MS
from service.runtime.batcher import CallTiming, MicroBatcher
from service.runtime.loop_monitor import LoopMonitor
from service.runtime.registry import LoadedModel, ModelRegistry
from service.settings import Settings
from service.stores.base import SessionStore
from service.stores.memory import MemorySessionStore
from service.stores.redis_store import RedisSessionStore


@dataclass(frozen=True)
class Forecast:
    frames: np.ndarray  # (horizon, joints_out, 3), the client's units, layout and frame (angle models: output)
    radius: np.ndarray | None  # (horizon, joints_out), the client's units, when an uncertainty was asked
    positions: np.ndarray | None = None  # (horizon, full_tree_joints, 3): an angle model's output "both"
    timing: CallTiming | None = None  # the window's queue wait and model call in the batcher
    observed: dict | None = None  # a stream's or session's observed coverage so far (OnlineRadii.report)

    def fields(self) -> dict:
        """frames, and radius, positions or observed coverage where there are some: the answer's JSON fields."""
        fields = {"frames": self.frames}
        if self.radius is not None:
            fields["radius"] = self.radius
        if self.positions is not None:
            fields["positions"] = self.positions
        return fields | (self.observed or {})


class Engine:
    """Models, their micro-batchers and the session stores; every method raises domain errors only."""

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
        self.sessions: SessionStore = self.streams if settings.session_store == "memory" else RedisSessionStore(
            settings.session_store, settings.max_sessions, settings.session_ttl_s)
        self._counters: dict[tuple[str, int], list] = {}  # the coverage counters of each model and horizon
        self.loop_monitor = LoopMonitor()

    def start(self) -> None:
        for batcher in self.batchers.values():
            batcher.start()
        self.loop_monitor.start()

    async def stop(self) -> None:
        await self.loop_monitor.stop()
        for batcher in self.batchers.values():
            await batcher.stop()
        await self.sessions.shutdown()

    def resolve(self, name: str | None, horizon: int | None, fmt: PoseFormat,
                uncertainty: float | None = None) -> tuple[LoadedModel, int]:
        """The model for a request and the horizon it will answer; the pose format (and the coverage asked,
        if any) must fit the model."""
        model = self.registry.resolve(name, horizon, world=fmt.frame == "world")
        fmt.check(model.card)
        if uncertainty is not None:
            calibration = model.card.calibration
            if calibration is None:
                raise UnsupportedUncertainty(f"model {model.card.name} has no uncertainty calibration")
            calibration.check(uncertainty, world=fmt.frame == "world")
        return model, horizon or model.card.horizon

    @staticmethod
    def client_poses(poses) -> np.ndarray:
        """Client poses (nested lists or an array) as float64, as sent: the truth the online radii score."""
        try:
            return np.asarray(poses, dtype=np.float64)
        except (ValueError, TypeError):
            raise InvalidPoses("poses must be a [frames][joints][3] array of numbers") from None

    @staticmethod
    def poses_in(poses: np.ndarray, fmt: PoseFormat, card: ModelCard) -> tuple[np.ndarray, np.ndarray | None]:
        """client_poses -> model-frame rows and world motion; bad input raises and changes nothing."""
        if card.representation == "expmap":
            return angles.angles_in(poses, fmt, card), None
        return to_model_frame(poses, fmt, card)

    def observe(self, online: OnlineRadii, poses: np.ndarray, count: int, model: str) -> None:
        """Scores a stream's or session's earlier radii on its newest client poses; counts them in the metrics."""
        scored, covered = online.scored.copy(), online.covered.copy()
        online.observe(poses, count)
        for _, frame, scored_total, covered_total in self._coverage_counters(model, online.horizon):
            if online.scored[frame] > scored[frame]:
                scored_total.inc(int(online.scored[frame] - scored[frame]))
                covered_total.inc(float(online.covered[frame] - covered[frame]))

    @staticmethod
    def adapted(online: OnlineRadii, forecast: Forecast, count: int) -> Forecast:
        """The forecast of the window ending at pose `count`, with its online radii and the coverage so far."""
        if forecast.radius is None:
            return forecast
        radius = online.issue(forecast.frames, forecast.radius, count).astype(np.float32)
        return replace(forecast, radius=radius, observed=online.report())

    def closed(self, online: OnlineRadii, model: str) -> None:
        """A stream's end: its observed coverage at each reported time goes to the histogram."""
        observed = online.observed()
        for ms, frame, _, _ in self._coverage_counters(model, online.horizon):
            if online.scored[frame]:
                METRICS.stream_coverage.labels(model=model, ms=str(ms)).observe(float(observed[frame]))

    def _coverage_counters(self, model: str, horizon: int) -> list:
        """(ms, future frame index, scored counter, covered counter) at the reported times within `horizon`."""
        key = (model, horizon)
        if key not in self._counters:
            fps = self.registry.models[model].card.fps
            frames = [(ms, round(ms * fps / 1000) - 1) for ms in REPORTED_MS]
            self._counters[key] = [(ms, frame, METRICS.radii_scored.labels(model=model, ms=str(ms)),
                                    METRICS.radii_covered.labels(model=model, ms=str(ms)))
                                   for ms, frame in frames if 0 <= frame < horizon]
        return self._counters[key]

    async def forecast(self, model: LoadedModel, horizon: int, fmt: PoseFormat, windows: np.ndarray,
                       motions: list[np.ndarray | None], uncertainty: float | None = None) -> list[Forecast]:
        """(n, input_frames, joints*3) model-frame windows -> n forecasts in the client's format."""
        future, timings = await self.batchers[model.card.name].predict(windows)
        card = model.card
        if card.representation == "expmap":
            return [self._angle_forecast(f[:horizon], fmt, card, timing) for f, timing in zip(future, timings)]
        radii = None if uncertainty is None else self._radii(card, windows, motions, fmt, uncertainty, horizon)
        root_path = self.registry.root_path_for(card) if fmt.frame == "world" else None
        answers = client_answers(future[:, :horizon], windows, motions, fmt, card, root_path)
        return [Forecast(answer, None if radii is None else radii[i], timing=timing)
                for i, (answer, timing) in enumerate(zip(answers, timings))]

    @staticmethod
    def _angle_forecast(future: np.ndarray, fmt: PoseFormat, card, timing: CallTiming) -> Forecast:
        """An angle model's answer: exp-maps, positions by forward kinematics, or both, as the client asked."""
        rows = angles.whole_rows(future, card)
        if fmt.output == "positions":
            return Forecast(angles.positions_out(rows, fmt.units, card), None, timing=timing)
        positions = angles.positions_out(rows, fmt.units, card) if fmt.output == "both" else None
        return Forecast(angles.angles_out(rows, fmt.layout, card), None, positions, timing)

    @staticmethod
    def _radii(card, windows: np.ndarray, motions: list, fmt: PoseFormat, coverage: float,
               horizon: int) -> list[np.ndarray]:
        """Each window's radii in the client's units and layout (the full tree, in the world frame)."""
        if fmt.frame == "world":
            radii = card.calibration.world_radii(windows, np.stack([m[-2:] for m in motions]), coverage, horizon,
                                                 list(card.used_joints), card.full_tree_joints)
            return [radius_to_client(r, fmt, card, full_tree=True) for r in radii]
        return [radius_to_client(r, fmt, card) for r in card.calibration.radii(windows, coverage, horizon)]

    async def predict_poses(self, model: LoadedModel, horizon: int, fmt: PoseFormat, windows_poses: list,
                            uncertainty: float | None = None) -> list[Forecast]:
        """Whole windows of client poses -> their forecasts in the client's format (one model call)."""
        rows, motions = [], []
        for poses in windows_poses:
            window, motion = self.poses_in(self.client_poses(poses), fmt, model.card)
            if len(window) != model.card.input_frames:
                raise InvalidPoses(f"a window is exactly {model.card.input_frames} poses, got {len(window)}")
            rows.append(window)
            motions.append(motion)
        return await self.forecast(model, horizon, fmt, np.stack(rows), motions, uncertainty)
