"""Both session stores pass the same behaviour tests; the Redis one against a real redis-server on loopback,
including two stores (two replicas) sharing one Redis, and an outage the service survives."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.core.errors import SessionLimitReached, UnknownSession
from service.core.frames import PoseFormat
from service.stores.memory import MemorySessionStore
from service.stores.redis_store import RedisSessionStore
from tests.conftest import make_settings, walking_poses


class StoreFactory:
    """Stores of one kind; Redis stores made by one factory share one server, as replicas do."""

    def __init__(self, kind: str, request) -> None:
        self.kind, self.request, self.stores = kind, request, []

    def __call__(self, max_sessions: int = 10, ttl_s: float = 60.0):
        if self.kind == "memory":
            store = MemorySessionStore(max_sessions, ttl_s)
        else:
            store = RedisSessionStore(self.request.getfixturevalue("redis_server").url, max_sessions, ttl_s)
        self.stores.append(store)
        return store

    def run(self, scenario) -> None:
        """Runs the scenario, then closes its stores, in one event loop (the clients belong to it)."""
        async def closing() -> None:
            try:
                await scenario()
            finally:
                for store in self.stores:
                    await store.shutdown()
        asyncio.run(closing())


@pytest.fixture(params=["memory", "redis"])
def make_store(request):
    return StoreFactory(request.param, request)


def rows(count: int, seed: int = 0) -> np.ndarray:
    return walking_poses(count, seed=seed).reshape(count, -1).astype(np.float32)


def test_the_window_slides_and_keeps_the_newest_poses(make_store, registry):
    model = registry.models["h36m-small-t10"]

    async def scenario() -> None:
        store = make_store()
        view = await store.create(model.card, 10, PoseFormat(units="m"))
        session_id = view.meta.session_id
        assert view.buffered == 0 and view.window is None
        poses = rows(13)
        view = await store.append(session_id, poses[:9], None)
        assert view.buffered == 9 and view.window is None and view.count == 9
        view = await store.append(session_id, poses[9:10], None)
        np.testing.assert_array_equal(view.window, poses[:10])
        view = await store.append(session_id, poses[10:], None)
        np.testing.assert_array_equal(view.window, poses[3:])
        got = await store.get(session_id)
        np.testing.assert_array_equal(got.window, poses[3:])
        assert got.count == 13 and got.meta.pose_format == PoseFormat(units="m") and got.meta.model == model.card.name
        assert await store.count() == 1

    make_store.run(scenario)


def test_an_append_of_more_than_a_window_keeps_the_newest_poses_in_order(make_store, registry):
    """15 poses at once, and 3 then 12: the window is exactly the newest 10, oldest first (the world motion
    likewise its newest 10 rows)."""
    model = registry.models["h36m-small-t10"]
    poses = rows(15)
    assert len(np.unique(poses, axis=0)) == 15  # every pose tells where it came from
    motion = np.arange(15 * 4, dtype=np.float64).reshape(15, 4)

    async def scenario() -> None:
        store = make_store()
        at_once = (await store.create(model.card, 10, PoseFormat())).meta.session_id
        view = await store.append(at_once, poses, motion)
        assert view.count == 15 and view.buffered == 10
        np.testing.assert_array_equal(view.window, poses[5:])
        np.testing.assert_array_equal(view.world, motion[-10:])
        np.testing.assert_array_equal((await store.get(at_once)).window, poses[5:])

        onto_three = (await store.create(model.card, 10, PoseFormat())).meta.session_id
        view = await store.append(onto_three, poses[:3], motion[:3])
        assert view.window is None and view.buffered == 3
        view = await store.append(onto_three, poses[3:], motion[3:])
        assert view.count == 15
        np.testing.assert_array_equal(view.window, poses[5:])
        np.testing.assert_array_equal(view.world, motion[-10:])
        view = await store.append(onto_three, poses[:1], None)  # and it slides on from there
        np.testing.assert_array_equal(view.window, np.concatenate([poses[6:], poses[:1]]))

    make_store.run(scenario)


def test_an_angle_model_session_keeps_its_rows_and_output(make_store, angle_models_dir):
    from service.core.onnx_options import open_model
    from service.runtime.registry import LoadedModel

    path = angle_models_dir / "h36m-fresh-expmap-t10.onnx"
    model = LoadedModel(path, *open_model(path))
    fmt = PoseFormat(layout="h36m_expmap", output="both")

    async def scenario() -> None:
        store = make_store()
        session_id = (await store.create(model.card, 10, fmt)).meta.session_id
        angles = np.random.default_rng(0).normal(scale=0.3, size=(11, model.card.nodes)).astype(np.float32)
        await store.append(session_id, angles[:4], None)
        view = await store.append(session_id, angles[4:], None)
        np.testing.assert_array_equal(view.window, angles[1:])
        assert (await store.get(session_id)).meta.pose_format == fmt

    make_store.run(scenario)


@pytest.mark.parametrize("layout", ["h36m32", "h36m17"])
def test_a_session_keeps_its_whole_pose_format(make_store, registry, layout):
    fmt = PoseFormat(units="m", layout=layout, frame="world", up="z")

    async def scenario() -> None:
        store = make_store()
        session_id = (await store.create(registry.models["h36m-small-t10"].card, 10, fmt)).meta.session_id
        assert (await store.get(session_id)).meta.pose_format == fmt
        assert (await store.meta(session_id)).pose_format == fmt

    make_store.run(scenario)


def test_world_motion_keeps_a_windows_worth_of_frames(make_store, registry):
    async def scenario() -> None:
        store = make_store()
        session_id = (await store.create(registry.models["h36m-small-t10"].card, 10, PoseFormat())).meta.session_id
        motion = np.arange(56, dtype=np.float64).reshape(14, 4)
        view = await store.append(session_id, rows(5), motion[:5])
        np.testing.assert_array_equal(view.world, motion[:5])  # what has come so far
        view = await store.append(session_id, rows(9, seed=1), motion[5:])
        np.testing.assert_array_equal(view.world, motion[-10:])  # what a root-path model reads

    make_store.run(scenario)


def test_unknown_sessions_limits_and_deletion(make_store, registry):
    model = registry.models["h36m-small-t10"]

    async def scenario() -> None:
        store = make_store(max_sessions=2)
        for call in (store.get("nope"), store.meta("nope"), store.append("nope", rows(1), None)):
            with pytest.raises(UnknownSession):
                await call
        assert await store.delete("nope") is False
        first = (await store.create(model.card, 10, PoseFormat())).meta.session_id
        await store.create(model.card, 10, PoseFormat())
        with pytest.raises(SessionLimitReached):
            await store.create(model.card, 10, PoseFormat())
        assert await store.delete(first) is True
        await store.create(model.card, 10, PoseFormat())  # the freed place is usable
        with pytest.raises(UnknownSession):
            await store.append(first, rows(1), None)

    make_store.run(scenario)


def test_idle_sessions_expire_and_free_their_place(make_store, registry):
    model = registry.models["h36m-small-t10"]

    async def scenario() -> None:  # margins of 0.4 s either side of the TTL: a busy machine cannot blur them
        store = make_store(max_sessions=1, ttl_s=1.0)
        session_id = (await store.create(model.card, 10, PoseFormat())).meta.session_id
        await asyncio.sleep(0.6)
        await store.append(session_id, rows(1), None)  # activity keeps it alive
        await asyncio.sleep(0.6)
        assert (await store.get(session_id)).count == 1
        await asyncio.sleep(1.0)
        with pytest.raises(UnknownSession):
            await store.get(session_id)
        assert await store.count() == 0
        await store.create(model.card, 10, PoseFormat())

    make_store.run(scenario)


def test_replicas_share_sessions_and_the_limit(redis_server, registry):
    model = registry.models["h36m-small-t10"]

    async def scenario() -> None:
        first, second = (RedisSessionStore(redis_server.url, 2, 60.0) for _ in range(2))
        try:
            session_id = (await first.create(model.card, 10, PoseFormat())).meta.session_id
            poses = rows(10)
            await first.append(session_id, poses[:5], None)
            view = await second.append(session_id, poses[5:], None)  # the other replica continues the window
            np.testing.assert_array_equal(view.window, poses)
            await second.create(model.card, 10, PoseFormat())
            with pytest.raises(SessionLimitReached):
                await first.create(model.card, 10, PoseFormat())
        finally:
            await first.shutdown()
            await second.shutdown()

    asyncio.run(scenario())


def test_the_service_survives_a_redis_outage_and_recovers(redis_server, models_dir):
    window = walking_poses()
    settings = make_settings(models_dir=models_dir, session_store=redis_server.url)
    with TestClient(create_app(settings)) as client:
        session_id = client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"]
        answer = client.post(f"/v1/sessions/{session_id}/poses", json={"poses": window.tolist()}).json()
        direct = client.post("/v1/predict", json={"poses": window.tolist(), "horizon": 10}).json()["frames"]
        np.testing.assert_allclose(answer["prediction"]["frames"], direct, atol=1e-3)
        assert client.get("/readyz").json() == {"status": "ready"}

        redis_server.stop()
        refused = client.post("/v1/sessions", json={"horizon": 10})
        assert refused.status_code == 503 and refused.headers["retry-after"] == "1"
        assert refused.json()["error"]["code"] == "session_store_unavailable"
        appended = client.post(f"/v1/sessions/{session_id}/poses", json={"poses": window[:1].tolist()})
        assert appended.status_code == 503
        assert client.post("/v1/predict", json={"poses": window.tolist(), "horizon": 10}).status_code == 200
        with client.websocket_connect("/v1/stream") as ws:  # streams keep their window in the process
            ws.send_json({"type": "hello", "horizon": 10})
            assert ws.receive_json()["type"] == "ready"
            for seq, pose in enumerate(window):
                ws.send_json({"type": "pose", "seq": seq, "joints": pose.tolist()})
            assert ws.receive_json()["type"] == "prediction"
        ready = client.get("/readyz")
        assert ready.status_code == 200 and ready.json()["status"] == "degraded"
        assert "session store unreachable" in ready.json()["detail"]
        assert client.get("/metrics").status_code == 200

        redis_server.start()  # an empty Redis: the old session is gone, new ones work at once
        assert client.get("/readyz").json() == {"status": "ready"}
        assert client.post("/v1/sessions", json={"horizon": 10}).status_code == 201
        gone = client.post(f"/v1/sessions/{session_id}/poses", json={"poses": window[:1].tolist()})
        assert gone.json()["error"]["code"] == "unknown_session"
