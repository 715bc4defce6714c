"""Per-client sliding windows of the latest poses, with TTL eviction and a session limit.

Two stores share one async interface (SessionView in, SessionView out): the embedded memory store, and
service.redis_store for sessions shared by several workers or replicas. Websocket streams always keep their
window in the process that holds the connection (MemorySessionStore.open), so they need no round trip.
"""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass, field

import numpy as np

from service.errors import SessionLimitReached, UnknownSession
from service.frames import PoseFormat
from service.registry import LoadedModel

WORLD_ROWS = 2  # root xyz + heading of the latest two frames: enough to extrapolate at constant velocity


def new_session_id() -> str:
    return secrets.token_hex(16)  # 128 random bits: a session is reachable only with its id


@dataclass(frozen=True)
class SessionMeta:
    """What a session was created with; it never changes, so a store may cache it."""

    session_id: str
    model: str
    horizon: int
    pose_format: PoseFormat
    every: int
    uncertainty: float | None = None  # the coverage of the radii its predictions carry, if asked


@dataclass(frozen=True)
class SessionView:
    """A session as a store reports it after create, append or get."""

    meta: SessionMeta
    count: int  # poses received since creation
    input_frames: int
    window: np.ndarray | None  # (input_frames, joints*3) float32 once full, else None
    world: np.ndarray | None  # (<=2, 4) latest root xyz + heading, world frame only

    @property
    def buffered(self) -> int:
        return min(self.count, self.input_frames)


@dataclass
class Session:
    """A ring buffer of the latest `input_frames` model-frame poses (float32 mm, joints*3)."""

    session_id: str
    model: LoadedModel
    horizon: int
    pose_format: PoseFormat
    every: int = 1
    uncertainty: float | None = None
    buffer: np.ndarray = field(init=False)
    world: np.ndarray | None = field(init=False, default=None)
    count: int = 0
    last_used: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        card = self.model.card
        self.buffer = np.zeros((card.input_frames, card.nodes), np.float32)

    @property
    def buffered(self) -> int:
        return min(self.count, len(self.buffer))

    def append(self, poses: np.ndarray, motion: np.ndarray | None = None) -> None:
        """Appends (n, joints*3) model-frame poses (and their world motion); keeps the newest ones."""
        size = len(self.buffer)
        self.count += len(poses)
        self.buffer = np.concatenate([self.buffer[len(poses[-size:]):], poses[-size:]])
        if motion is not None:
            recent = motion if self.world is None else np.concatenate([self.world, motion])
            self.world = recent[-WORLD_ROWS:]
        self.last_used = time.monotonic()

    def window(self) -> np.ndarray | None:
        return self.buffer.copy() if self.buffered >= len(self.buffer) else None

    def meta(self) -> SessionMeta:
        return SessionMeta(self.session_id, self.model.card.name, self.horizon, self.pose_format, self.every,
                           self.uncertainty)

    def view(self) -> SessionView:
        return SessionView(self.meta(), self.count, len(self.buffer), self.window(),
                           None if self.world is None else self.world.copy())


class MemorySessionStore:
    """Sessions in this process's memory: nothing to install; lost on restart, not shared between workers."""

    def __init__(self, max_sessions: int, ttl_s: float) -> None:
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self._sessions: dict[str, Session] = {}

    def __len__(self) -> int:
        return len(self._sessions)

    def open(self, model: LoadedModel, horizon: int, pose_format: PoseFormat, every: int = 1,
             uncertainty: float | None = None) -> Session:
        """A new session object, for callers in this process (websocket streams)."""
        self.evict_expired()
        if len(self._sessions) >= self.max_sessions:
            raise SessionLimitReached(f"{self.max_sessions} sessions are open; close one or wait for expiry")
        session = Session(new_session_id(), model, horizon, pose_format, every, uncertainty)
        self._sessions[session.session_id] = session
        return session

    def require(self, session_id: str) -> Session:
        session = self._sessions.get(session_id)
        if session is not None and time.monotonic() - session.last_used > self.ttl_s:
            del self._sessions[session_id]
            session = None
        if session is None:
            raise UnknownSession()
        return session

    def close(self, session_id: str) -> bool:
        return self._sessions.pop(session_id, None) is not None

    def evict_expired(self) -> int:
        now = time.monotonic()
        expired = [k for k, s in self._sessions.items() if now - s.last_used > self.ttl_s]
        for key in expired:
            del self._sessions[key]
        return len(expired)

    # the store interface (service.redis_store.RedisSessionStore has the same)
    async def create(self, model: LoadedModel, horizon: int, pose_format: PoseFormat,
                     uncertainty: float | None = None) -> SessionView:
        return self.open(model, horizon, pose_format, uncertainty=uncertainty).view()

    async def meta(self, session_id: str) -> SessionMeta:
        return self.require(session_id).meta()

    async def append(self, session_id: str, rows: np.ndarray, motion: np.ndarray | None) -> SessionView:
        session = self.require(session_id)
        session.append(rows, motion)
        return session.view()

    async def get(self, session_id: str) -> SessionView:
        return self.require(session_id).view()

    async def delete(self, session_id: str) -> bool:
        return self.close(session_id)

    async def count(self) -> int:
        return len(self._sessions)

    async def problem(self) -> str | None:
        """Why the store cannot serve now, or None: memory always can."""
        return None

    async def shutdown(self) -> None:
        return None
