"""Bad input: the service's own OpenAPI schema fuzzed (schemathesis), and property tests (hypothesis)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.conftest import walking_poses

POSES = walking_poses()


@pytest.fixture(scope="module")
def live_server():
    from tests.conftest import _start_process, _stop_process

    process, base, _ = _start_process()
    yield base
    _stop_process(process)


@pytest.mark.slow
def test_the_openapi_schema_fuzzed_gives_no_5xx_and_conforming_responses(live_server, tmp_path):
    """schemathesis against the service's own schema: every check but positive-data acceptance, which
    cannot hold because the joint count a model accepts (22, 25, 32, 38) is not expressible in the schema."""
    result = subprocess.run(
        [sys.executable, "-m", "schemathesis.cli", "run", f"{live_server}/openapi.json", "--checks", "all",
         "--exclude-checks", "positive_data_acceptance", "-n", "30", "--generation-deterministic",
         "--request-timeout", "10"],
        capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stdout[-6000:]


numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30),
                    st.text(max_size=3), st.none(), st.booleans())
json_values = st.recursive(numbers, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                            st.dictionaries(st.text(max_size=5), inner, max_size=3)),
                           max_leaves=30)
wrong_poses = st.one_of(
    json_values,
    st.lists(st.lists(st.lists(numbers, min_size=0, max_size=4), max_size=23), max_size=11),
    st.integers(1, 30).flatmap(lambda n: st.just(np.full((n, 22, 3), 1e12).tolist())),
)


def _json(value) -> bytes:
    return json.dumps(value, allow_nan=True).encode()


@pytest.mark.slow
@given(poses=wrong_poses)
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
def test_malformed_pose_payloads_get_a_4xx_and_change_no_session(client_session, poses):
    client, session_id = client_session
    before = client.get(f"/v1/sessions/{session_id}").json()["received"]
    appended = 0
    for path in ("/v1/predict", f"/v1/sessions/{session_id}/poses"):
        response = client.post(path, content=_json({"poses": poses, "horizon": 10}),
                               headers={"content-type": "application/json"})
        if response.status_code == 200:  # well-formed poses drawn by chance are a legal request
            appended = len(poses) if path.endswith("/poses") else appended
            continue
        assert 400 <= response.status_code < 500, response.text
        assert set(response.json()["error"]) == {"code", "message", "details"}
    after = client.get(f"/v1/sessions/{session_id}").json()["received"]
    assert after == before + appended  # a refused append added nothing; an accepted one all its poses


@given(message=json_values)
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
def test_arbitrary_websocket_messages_get_an_error_and_change_nothing(client_session, message):
    client, _ = client_session
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "horizon": 10})
        session_id = ws.receive_json()["session_id"]
        if isinstance(message, dict):
            message.pop("type", None)  # a valid type with junk is covered by the pose cases
        ws.send_text(json.dumps(message, allow_nan=False) if _finite(message) else "[]")
        answer = ws.receive_json()
        assert answer["type"] == "error" and answer["code"]
        assert client.get(f"/v1/sessions/{session_id}").json()["received"] == 0


@given(joints=st.lists(st.lists(numbers, max_size=4), max_size=25), seq=st.one_of(st.integers(), numbers))
@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
def test_bad_pose_messages_leave_the_stream_window_unchanged(client_session, joints, seq):
    client, _ = client_session
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "horizon": 10})
        session_id = ws.receive_json()["session_id"]
        text = json.dumps({"type": "pose", "seq": seq, "joints": joints}, allow_nan=True)
        if "NaN" in text or "Infinity" in text:
            return  # not JSON: covered by the close-code tests
        ws.send_text(text)
        answer = ws.receive_json()
        assert answer["type"] == "error"
        assert client.get(f"/v1/sessions/{session_id}").json()["received"] == 0


def test_deep_json_is_refused_without_a_crash(client_session):
    client, _ = client_session
    deep = "[" * 5000 + "]" * 5000
    response = client.post("/v1/predict", content=deep.encode(), headers={"content-type": "application/json"})
    assert 400 <= response.status_code < 500


def _finite(value) -> bool:
    try:
        json.dumps(value, allow_nan=False)
        return True
    except ValueError:
        return False


@pytest.fixture(scope="module")
def client_session(models_dir):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from tests.conftest import make_settings

    with TestClient(create_app(make_settings(models_dir=models_dir))) as client:
        session_id = client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"]
        yield client, session_id
