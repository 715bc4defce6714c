"""Faults: limits, expiry, failing inference, vanishing and slow clients."""

from __future__ import annotations

import asyncio
import json
import time

import pytest
import websockets
from fastapi.testclient import TestClient

from service.app import create_app
from service.runtime.registry import LoadedModel
from tests.conftest import make_settings, metric_value, walking_poses

POSES = walking_poses(40)


def app_client(models_dir, **settings) -> TestClient:
    return TestClient(create_app(make_settings(models_dir=models_dir, **settings)))


def test_max_sessions_refuses_clearly_and_recovers(models_dir):
    with app_client(models_dir, max_sessions=2) as client:
        ids = [client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"] for _ in range(2)]
        refused = client.post("/v1/sessions", json={"horizon": 10})
        assert refused.status_code == 429 and refused.json()["error"]["code"] == "session_limit_reached"
        assert refused.headers["retry-after"] == "5"
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"type": "hello", "horizon": 10})
            assert ws.receive_json()["code"] == "session_limit_reached"
        client.delete(f"/v1/sessions/{ids[0]}")
        assert client.post("/v1/sessions", json={"horizon": 10}).status_code == 201


def test_idle_sessions_expire(models_dir):
    with app_client(models_dir, session_ttl_s=1.0) as client:
        session_id = client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"]
        assert client.get(f"/v1/sessions/{session_id}").status_code == 200
        time.sleep(1.2)
        assert client.get(f"/v1/sessions/{session_id}").json()["error"]["code"] == "unknown_session"


def test_a_full_queue_sheds_with_retry_after(models_dir):
    with app_client(models_dir, max_queue=2) as client:
        windows = [{"poses": POSES[:10].tolist()}] * 3
        shed = client.post("/v1/predict/batch", json={"windows": windows, "horizon": 10})
        assert shed.status_code == 429 and shed.json()["error"]["code"] == "overloaded"
        assert shed.headers["retry-after"] == "1"
        assert client.post("/v1/predict", json={"poses": POSES[:10].tolist(), "horizon": 10}).status_code == 200
        assert metric_value(client.get("/metrics").text, "mgcn_shed_total") == 1


def test_a_failing_inference_answers_500_and_the_server_keeps_serving(models_dir, monkeypatch):
    real_predict = LoadedModel.predict
    failures = {"left": 1}

    def flaky(self, windows):
        if failures["left"]:
            failures["left"] -= 1
            raise RuntimeError("simulated onnxruntime failure in /secret/path/model.onnx")
        return real_predict(self, windows)

    with app_client(models_dir) as client:
        monkeypatch.setattr(LoadedModel, "predict", flaky)  # after start-up: warm-up stays real
        failed = client.post("/v1/predict", json={"poses": POSES[:10].tolist(), "horizon": 10})
        assert failed.status_code == 500
        assert failed.json()["error"]["code"] == "inference_failed" and "secret" not in failed.text
        assert client.post("/v1/predict", json={"poses": POSES[:10].tolist(), "horizon": 10}).status_code == 200


@pytest.mark.slow
def test_a_vanishing_client_frees_its_session(start_server):
    _, base, port = start_server()

    async def vanish() -> str:
        ws = await websockets.connect(f"ws://127.0.0.1:{port}/v1/stream")
        await ws.send(json.dumps({"type": "hello", "horizon": 10}))
        session_id = json.loads(await ws.recv())["session_id"]
        for seq in range(5):
            await ws.send(json.dumps({"type": "pose", "seq": seq, "joints": POSES[seq].tolist()}))
        ws.transport.abort()  # no close frame: the client just disappears
        return session_id

    import httpx

    session_id = asyncio.run(vanish())
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        if httpx.get(f"{base}/v1/sessions/{session_id}").status_code == 404:
            break
        time.sleep(0.1)
    assert httpx.get(f"{base}/v1/sessions/{session_id}").status_code == 404


@pytest.mark.slow
def test_a_slow_reader_gets_the_newest_prediction_not_a_backlog(start_server):
    _, _, port = start_server(MGCN_WS_MAX_MESSAGES_PER_S="100000")

    async def flood_then_read() -> list[dict]:
        async with websockets.connect(f"ws://127.0.0.1:{port}/v1/stream", max_queue=None) as ws:
            await ws.send(json.dumps({"type": "hello", "horizon": 25}))
            await ws.recv()
            poses = walking_poses(400)
            for seq, pose in enumerate(poses):  # never reading while sending
                await ws.send(json.dumps({"type": "pose", "seq": seq, "joints": pose.tolist()}))
            received = []
            try:
                while True:
                    received.append(json.loads(await asyncio.wait_for(ws.recv(), 2.0)))
            except TimeoutError:
                return received

    received = asyncio.run(flood_then_read())
    predictions = [m for m in received if m["type"] == "prediction"]
    assert predictions and predictions[-1]["seq"] == 399  # the newest window is always answered
    assert len(predictions) < 391  # not one per pose: superseded predictions were dropped, not queued


def test_the_message_rate_per_connection_is_limited(models_dir):
    with app_client(models_dir, ws_max_messages_per_s=20) as client:
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"type": "hello", "horizon": 10})
            ws.receive_json()
            for seq in range(40):
                ws.send_json({"type": "pose", "seq": seq, "joints": POSES[0].tolist()})
            codes = set()
            for _ in range(10):
                message = ws.receive_json()
                codes.add(message.get("code"))
                if "rate_limited" in codes:
                    break
            assert "rate_limited" in codes
