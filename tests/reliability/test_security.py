"""Security: API key on every route but the health checks, loopback by default, unguessable sessions."""

from __future__ import annotations

import re

import numpy as np
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from tests.conftest import make_settings, walking_poses

PROTECTED = [("get", "/v1/models"), ("post", "/v1/predict"), ("post", "/v1/predict/batch"),
             ("post", "/v1/sessions"), ("get", "/v1/sessions/abc"), ("delete", "/v1/sessions/abc"),
             ("post", "/v1/sessions/abc/poses"), ("get", "/metrics"), ("get", "/docs"), ("get", "/openapi.json"),
             ("get", "/"), ("get", "/web/index.html"), ("get", "/docs-assets/swagger-ui.css"), ("get", "/nowhere")]


def test_every_route_but_health_needs_the_key(models_dir):
    with TestClient(create_app(make_settings(models_dir=models_dir, api_key="s3cret"))) as client:
        assert client.get("/healthz").status_code == 200 and client.get("/readyz").status_code == 200
        for method, path in PROTECTED:
            for headers in ({}, {"X-API-Key": "wrong"}, {"Authorization": "Bearer wrong"}):
                response = client.request(method, path, headers=headers, json={})
                assert response.status_code == 401, (method, path, headers)
                assert response.json()["error"]["code"] == "unauthorized"
        for path in ("/v1/models", "/metrics", "/docs", "/openapi.json", "/", "/web/index.html"):
            assert client.get(path, headers={"X-API-Key": "s3cret"}).status_code == 200, path
        assert client.get("/v1/models", headers={"Authorization": "Bearer s3cret"}).status_code == 200
        window = {"poses": walking_poses().tolist(), "horizon": 10}
        assert client.post("/v1/predict", json=window, headers={"X-API-Key": "s3cret"}).status_code == 200


def test_an_empty_key_as_compose_files_pass_an_unset_variable_means_no_key(models_dir, monkeypatch):
    monkeypatch.setenv("MGCN_API_KEY", "")
    settings = Settings(models_dir=models_dir)
    assert settings.api_key is None
    with TestClient(create_app(settings)) as client:
        window = {"poses": walking_poses().tolist(), "horizon": 10}
        assert client.post("/v1/predict", json=window).status_code == 200


def test_defaults_bind_loopback_and_limit_bodies():
    settings = Settings()
    assert settings.host == "127.0.0.1"
    assert settings.api_key is None and settings.max_body_bytes <= 1_000_000


def test_session_ids_are_random_128_bit(client):
    """32 lowercase hex digits, distinct, and each of the 128 bits set in about half of the ids: a counter, a
    timestamp or a shorter random part would leave bits (nearly) constant. For a fair bit, a share outside
    0.3-0.7 of 201 ids has odds of about 1e-8."""
    ids = [client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"] for _ in range(200)]
    with client.websocket_connect("/v1/stream") as ws:  # a stream's session id is drawn the same way
        ws.send_json({"type": "hello", "horizon": 10})
        ids.append(ws.receive_json()["session_id"])
    assert all(re.fullmatch("[0-9a-f]{32}", i) for i in ids), ids[:3]
    assert len(set(ids)) == len(ids)
    bits = np.array([[int(i, 16) >> bit & 1 for bit in range(128)] for i in ids])
    share = bits.mean(axis=0)
    assert share.min() > 0.3 and share.max() < 0.7, (share.min(), share.max())


def test_the_api_key_is_not_in_any_response_or_the_settings_repr(models_dir):
    settings = make_settings(models_dir=models_dir, api_key="s3cret")
    assert "s3cret" not in repr(settings)
    with TestClient(create_app(settings)) as client:
        assert "s3cret" not in client.get("/v1/models", headers={"X-API-Key": "s3cret"}).text
