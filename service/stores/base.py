"""What every session store keeps and answers: the SessionStore protocol and the views it returns.

Two stores implement it: the embedded memory store (service.stores.memory) and Redis, for sessions shared by
several workers or replicas (service.stores.redis_store). The engine holds one of them and nothing else.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from service.core.card import ModelCard
from service.core.frames import PoseFormat
from service.core.online import OnlineRadii

WORLD_ROWS = 10  # root xyz + heading of a window's frames: what a root-path model reads (constant velocity: 2)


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
    adapt: bool = True  # with an uncertainty: radii corrected online by the session's own scored predictions

    def online_radii(self, card: ModelCard) -> OnlineRadii | None:
        """A fresh online state for this session's radii, or None where it asks for none."""
        if self.uncertainty is None:
            return None
        return OnlineRadii(self.uncertainty, self.horizon, self.pose_format.joints_in(card), self.adapt)


@dataclass(frozen=True)
class SessionView:
    """A session as a store reports it after create, append or get."""

    meta: SessionMeta
    count: int  # poses received since creation
    input_frames: int
    window: np.ndarray | None  # (input_frames, joints*3) float32 once full, else None
    world: np.ndarray | None  # (<=WORLD_ROWS, 4) latest root xyz + heading, world frame only
    online: OnlineRadii | None = None  # the radii's online state, when the session asked for an uncertainty

    @property
    def buffered(self) -> int:
        return min(self.count, self.input_frames)


class SessionStore(Protocol):
    """HTTP sessions: a sliding window of the latest poses per session id, with TTL expiry and a limit."""

    async def create(self, card: ModelCard, horizon: int, pose_format: PoseFormat,
                     uncertainty: float | None = None, adapt: bool = True) -> SessionView: ...

    async def meta(self, session_id: str) -> SessionMeta: ...

    async def append(self, session_id: str, rows: np.ndarray, motion: np.ndarray | None) -> SessionView:
        """Adds (n, nodes) model-frame rows (and their world motion); the window keeps the newest ones."""
        ...

    async def save_online(self, session_id: str, online: OnlineRadii, count: int) -> bool:
        """Keeps the online state updated after the append that returned pose count `count`; False (and
        nothing written) where the session is gone or another append came in between."""
        ...

    async def get(self, session_id: str) -> SessionView: ...

    async def delete(self, session_id: str) -> bool: ...

    async def count(self) -> int: ...

    async def problem(self) -> str | None:
        """Why the store cannot serve now, or None."""
        ...

    async def shutdown(self) -> None: ...
