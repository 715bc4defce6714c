"""HTTP sessions in Redis, shared by every worker and replica: one atomic script per create, append and save.

Each session is a hash (its options, pose count, window as float32 bytes, world motion as float64 bytes,
the online radii's state as service.core.online writes it) that expires through Redis' own expiry; a sorted
set of session ids scored by expiry time enforces the session limit across replicas. The library
(redis.asyncio) speaks the protocol; scripts run by EVALSHA.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import cast

import numpy as np
import redis.asyncio as redis
from redis.exceptions import RedisError
from redis.typing import EncodableT

from service.core.card import ModelCard
from service.core.errors import SessionLimitReached, SessionStoreUnavailable, UnknownSession
from service.core.frames import PoseFormat
from service.core.online import OnlineRadii
from service.stores.base import WORLD_ROWS, SessionMeta, SessionView, new_session_id

KEY_PREFIX = "mgcn:{sessions}"  # one hash slot: the scripts touch the index and a session together
WORLD_ROW_BYTES = 4 * 8  # root x, y, z, heading as float64
META_CACHE = 10_000  # sessions whose (immutable) options this process remembers

_NOW_MS = "local t = redis.call('TIME') local now = tonumber(t[1]) * 1000 + math.floor(tonumber(t[2]) / 1000)"
CREATE = _NOW_MS + """
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
if redis.call('ZCARD', KEYS[1]) >= tonumber(ARGV[1]) then return 0 end
redis.call('ZADD', KEYS[1], now + tonumber(ARGV[2]), ARGV[3])
redis.call('HSET', KEYS[2], 'model', ARGV[4], 'horizon', ARGV[5], 'units', ARGV[6], 'layout', ARGV[7],
           'frame', ARGV[8], 'every', ARGV[9], 'frames', ARGV[10], 'row_bytes', ARGV[11], 'uncertainty', ARGV[12],
           'output', ARGV[13], 'up', ARGV[14], 'adapt', ARGV[15],
           'count', 0, 'window', '', 'world', '', 'online', '')
redis.call('PEXPIRE', KEYS[2], ARGV[2])
return 1
"""
APPEND = _NOW_MS + """
local h = redis.call('HMGET', KEYS[2], 'window', 'world', 'count', 'frames', 'row_bytes', 'online')
if not h[3] then return false end
local keep = tonumber(h[4]) * tonumber(h[5])
local window = h[1] .. ARGV[3]
if #window > keep then window = string.sub(window, #window - keep + 1) end
local world = h[2] .. ARGV[5]
local world_keep = tonumber(ARGV[6])
if #world > world_keep then world = string.sub(world, #world - world_keep + 1) end
local count = tonumber(h[3]) + tonumber(ARGV[4])
redis.call('HSET', KEYS[2], 'window', window, 'world', world, 'count', count)
redis.call('PEXPIRE', KEYS[2], ARGV[2])
redis.call('ZADD', KEYS[1], now + tonumber(ARGV[2]), ARGV[1])
return {window, world, count, h[4], h[6] or ''}
"""
SAVE_ONLINE = """
local count = redis.call('HGET', KEYS[1], 'count')
if not count or tonumber(count) ~= tonumber(ARGV[1]) then return 0 end
redis.call('HSET', KEYS[1], 'online', ARGV[2])
return 1
"""
COUNT = _NOW_MS + """
redis.call('ZREMRANGEBYSCORE', KEYS[1], '-inf', now)
return redis.call('ZCARD', KEYS[1])
"""


def _unavailable(error: RedisError) -> SessionStoreUnavailable:
    return SessionStoreUnavailable(f"the session store is unreachable ({type(error).__name__}); retry shortly")


class RedisSessionStore:
    def __init__(self, url: str, max_sessions: int, ttl_s: float, timeout_s: float = 0.5) -> None:
        self.max_sessions, self.ttl_ms = max_sessions, int(ttl_s * 1000)
        self.client = redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
        self._create = self.client.register_script(CREATE)
        self._append = self.client.register_script(APPEND)
        self._count = self.client.register_script(COUNT)
        self._save_online = self.client.register_script(SAVE_ONLINE)
        self._index = f"{KEY_PREFIX}:index"
        self._meta: OrderedDict[str, SessionMeta] = OrderedDict()

    def _key(self, session_id: str) -> str:
        return f"{KEY_PREFIX}:{session_id}"

    def _remember(self, meta: SessionMeta) -> None:
        self._meta[meta.session_id] = meta
        self._meta.move_to_end(meta.session_id)
        while len(self._meta) > META_CACHE:
            self._meta.popitem(last=False)

    async def create(self, card: ModelCard, horizon: int, pose_format: PoseFormat,
                     uncertainty: float | None = None, adapt: bool = True) -> SessionView:
        session_id = new_session_id()
        arguments: list[EncodableT] = [
                     self.max_sessions, self.ttl_ms, session_id, card.name, horizon, pose_format.units,
                     pose_format.layout, pose_format.frame, 1, card.input_frames, 4 * card.nodes,
                     "" if uncertainty is None else repr(uncertainty), pose_format.output, pose_format.up,
                     int(adapt)]
        try:
            created = await self._create(keys=[self._index, self._key(session_id)], args=arguments)
        except RedisError as error:
            raise _unavailable(error) from None
        if not created:
            raise SessionLimitReached(f"{self.max_sessions} sessions are open; close one or wait for expiry")
        meta = SessionMeta(session_id, card.name, horizon, pose_format, 1, uncertainty, adapt)
        self._remember(meta)
        return SessionView(meta, 0, card.input_frames, None, None, meta.online_radii(card))

    async def meta(self, session_id: str) -> SessionMeta:
        meta = self._meta.get(session_id)
        if meta is None:
            meta = (await self._fields(session_id))[0]
            self._remember(meta)
        return meta

    async def append(self, session_id: str, rows: np.ndarray, motion: np.ndarray | None) -> SessionView:
        meta = await self.meta(session_id)
        world = b"" if motion is None else np.ascontiguousarray(motion, "<f8").tobytes()
        arguments: list[EncodableT] = [session_id, self.ttl_ms, np.ascontiguousarray(rows, "<f4").tobytes(),
                                       len(rows), world, WORLD_ROWS * WORLD_ROW_BYTES]
        try:
            reply = await self._append(keys=[self._index, self._key(session_id)], args=arguments)
        except RedisError as error:
            raise _unavailable(error) from None
        if reply is None:
            self._meta.pop(session_id, None)
            raise UnknownSession()
        window, world_bytes, count, frames, online = reply
        return self._view(meta, window, world_bytes, int(count), int(frames), online)

    async def save_online(self, session_id: str, online: OnlineRadii, count: int) -> bool:
        try:
            saved = await self._save_online(keys=[self._key(session_id)], args=[count, online.to_bytes()])
        except RedisError as error:
            raise _unavailable(error) from None
        return bool(saved)

    async def get(self, session_id: str) -> SessionView:
        meta, fields = await self._fields(session_id)
        return self._view(meta, fields[b"window"], fields[b"world"], int(fields[b"count"]), int(fields[b"frames"]),
                          fields.get(b"online", b""))

    async def delete(self, session_id: str) -> bool:
        self._meta.pop(session_id, None)
        try:
            async with self.client.pipeline(transaction=True) as pipe:
                pipe.delete(self._key(session_id))  # queued on the pipeline (MULTI), sent by execute
                pipe.zrem(self._index, session_id)
                deleted, _ = await pipe.execute()
        except RedisError as error:
            raise _unavailable(error) from None
        return bool(deleted)

    async def count(self) -> int:
        try:
            return int(await self._count(keys=[self._index]))
        except RedisError as error:
            raise _unavailable(error) from None

    async def problem(self) -> str | None:
        try:
            await self.client.ping()
        except RedisError as error:
            return f"session store unreachable: {type(error).__name__}: {error}"
        return None

    async def shutdown(self) -> None:
        await self.client.aclose()

    async def _fields(self, session_id: str) -> tuple[SessionMeta, dict[bytes, bytes]]:
        try:  # bytes keys and values: the client is made without decode_responses
            fields = cast(dict[bytes, bytes], await self.client.hgetall(self._key(session_id)))
        except RedisError as error:
            raise _unavailable(error) from None
        if not fields:
            raise UnknownSession()
        fmt = PoseFormat.parse(units=fields[b"units"].decode(), layout=fields[b"layout"].decode(),
                               frame=fields[b"frame"].decode(), output=fields.get(b"output", b"native").decode(),
                               up=fields.get(b"up", b"y").decode())
        uncertainty = float(fields[b"uncertainty"]) if fields.get(b"uncertainty") else None
        meta = SessionMeta(session_id, fields[b"model"].decode(), int(fields[b"horizon"]), fmt, int(fields[b"every"]),
                           uncertainty, fields.get(b"adapt", b"1") == b"1")
        return meta, fields

    @staticmethod
    def _view(meta: SessionMeta, window: bytes, world: bytes, count: int, frames: int, online: bytes) -> SessionView:
        """A view from the hash's bytes; an online state not yet saved (before the first answer) is None."""
        full = np.frombuffer(window, "<f4").reshape(frames, -1).copy() if count >= frames else None
        motion = np.frombuffer(world, "<f8").reshape(-1, 4).copy() if world else None
        state = None
        if online and meta.uncertainty is not None:
            state = OnlineRadii.from_bytes(online, meta.uncertainty, meta.adapt)
        return SessionView(meta, count, frames, full, motion, state)
