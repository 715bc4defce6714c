"""Per-client sliding windows of the latest poses, with TTL eviction and a session limit."""

from __future__ import annotations

import secrets
import time
from dataclasses import dataclass, field

import numpy as np

from service.errors import SessionLimitReached, UnknownSession
from service.frames import PoseFormat
from service.registry import LoadedModel


@dataclass
class Session:
    """A ring buffer of the latest `input_frames` model-frame poses (float32 mm, joints*3)."""

    session_id: str
    model: LoadedModel
    horizon: int
    pose_format: PoseFormat
    every: int = 1
    buffer: np.ndarray = field(init=False)
    world: np.ndarray | None = field(init=False, default=None)  # (<=2, 4) latest root xyz + heading
    count: int = 0  # poses received since creation
    last_used: float = field(default_factory=time.monotonic)

    def __post_init__(self) -> None:
        card = self.model.card
        self.buffer = np.zeros((card.input_frames, 3 * card.joints), np.float32)

    @property
    def buffered(self) -> int:
        return min(self.count, len(self.buffer))

    def append(self, poses: np.ndarray, motion: np.ndarray | None = None) -> None:
        """Appends (n, joints*3) model-frame poses (and their world motion); keeps the newest ones."""
        size = len(self.buffer)
        self.count += len(poses)
        self.buffer = np.concatenate([self.buffer[len(poses[-size:]):], poses[-size:]])
        if motion is not None:
            self.world = motion[-2:] if self.world is None else np.concatenate([self.world, motion])[-2:]
        self.last_used = time.monotonic()

    def window(self) -> np.ndarray | None:
        return self.buffer.copy() if self.buffered >= len(self.buffer) else None


class SessionStore:
    def __init__(self, max_sessions: int, ttl_s: float) -> None:
        self.max_sessions = max_sessions
        self.ttl_s = ttl_s
        self._sessions: dict[str, Session] = {}

    def __len__(self) -> int:
        return len(self._sessions)

    def create(self, model: LoadedModel, horizon: int, pose_format: PoseFormat, every: int = 1) -> Session:
        self.evict_expired()
        if len(self._sessions) >= self.max_sessions:
            raise SessionLimitReached(f"{self.max_sessions} sessions are open; close one or wait for expiry")
        session_id = secrets.token_hex(16)  # 128 random bits: a session is reachable only with its id
        session = Session(session_id, model, horizon, pose_format, every)
        self._sessions[session_id] = session
        return session

    def get(self, session_id: str) -> Session | None:
        session = self._sessions.get(session_id)
        if session is not None and time.monotonic() - session.last_used > self.ttl_s:
            del self._sessions[session_id]
            return None
        return session

    def require(self, session_id: str) -> Session:
        session = self.get(session_id)
        if session is None:
            raise UnknownSession()
        return session

    def delete(self, session_id: str) -> bool:
        return self._sessions.pop(session_id, None) is not None

    def evict_expired(self) -> int:
        now = time.monotonic()
        expired = [k for k, s in self._sessions.items() if now - s.last_used > self.ttl_s]
        for key in expired:
            del self._sessions[key]
        return len(expired)
