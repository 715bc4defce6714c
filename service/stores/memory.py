"""Sessions in this process's memory: ring buffers of the latest poses, with TTL eviction and a session limit.

Websocket streams always keep their window here, in the process that holds the connection (open), so they
need no round trip; HTTP sessions use it through the SessionStore protocol when no Redis is configured.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from service.core.card import ModelCard
from service.core.errors import SessionLimitReached, UnknownSession
from service.core.frames import PoseFormat
from service.core.online import OnlineRadii
from service.stores.base import WORLD_ROWS, SessionMeta, SessionView, new_session_id


@dataclass
class Session:
    """A ring buffer of the latest `input_frames` model-frame poses (float32 mm, joints*3)."""

    session_id: str
    card: ModelCard
    horizon: int
    pose_format: PoseFormat
    every: int = 1
    uncertainty: float | None = None
    adapt: bool = True
    buffer: np.ndarray = field(init=False)
    online: OnlineRadii | None = field(init=False, default=None)
    world: np.ndarray | None = field(init=False, default=None)
    count: int = 0
    last_used: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        self.buffer = np.zeros((self.card.input_frames, self.card.nodes), np.float32)
        self.online = self.meta().online_radii(self.card)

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
        return SessionMeta(self.session_id, self.card.name, self.horizon, self.pose_format, self.every,
                           self.uncertainty, self.adapt)

    def view(self) -> SessionView:
        """The session's state; its online radii are the live object (updated in place, nothing to save)."""
        return SessionView(self.meta(), self.count, len(self.buffer), self.window(),
                           None if self.world is None else self.world.copy(), self.online)


class MemorySessionStore:
    """Sessions in this process's memory: nothing to install; lost on restart, not shared between workers."""

    def __init__(self, max_sessions: int, ttl_s: float) -> None:
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self._sessions: dict[str, Session] = {}

    def __len__(self) -> int:
        return len(self._sessions)

    def open(self, card: ModelCard, horizon: int, pose_format: PoseFormat, every: int = 1,
             uncertainty: float | None = None, adapt: bool = True) -> Session:
        """A new session object, for callers in this process (websocket streams)."""
        self.evict_expired()
        if len(self._sessions) >= self.max_sessions:
            raise SessionLimitReached(f"{self.max_sessions} sessions are open; close one or wait for expiry")
        session = Session(new_session_id(), card, horizon, pose_format, every, uncertainty, adapt)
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

    # the SessionStore protocol
    async def create(self, card: ModelCard, horizon: int, pose_format: PoseFormat,
                     uncertainty: float | None = None, adapt: bool = True) -> SessionView:
        return self.open(card, horizon, pose_format, uncertainty=uncertainty, adapt=adapt).view()

    async def meta(self, session_id: str) -> SessionMeta:
        return self.require(session_id).meta()

    async def append(self, session_id: str, rows: np.ndarray, motion: np.ndarray | None) -> SessionView:
        session = self.require(session_id)
        session.append(rows, motion)
        return session.view()

    async def save_online(self, session_id: str, online: OnlineRadii, count: int) -> bool:
        session = self._sessions.get(session_id)
        if session is None or session.count != count:
            return False
        session.online = online
        return True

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
