import struct

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from service.app import create_app
from tests.conftest import make_settings, walking_poses

POSES = walking_poses(30)


def hello(ws, **fields) -> dict:
    ws.send_json({"type": "hello", **fields})
    return ws.receive_json()


def test_stream_predicts_every_nth_pose_once_ten_are_buffered(client):
    with client.websocket_connect("/v1/stream") as ws:
        ready = hello(ws, horizon=25, every=5)
        assert ready["type"] == "ready" and ready["frames_shape"] == [25, 22, 3] and len(ready["session_id"]) == 32
        seqs = []
        for seq in range(20):
            ws.send_json({"type": "pose", "seq": seq, "joints": POSES[seq].tolist()})
            if seq in (9, 14, 19):
                message = ws.receive_json()
                assert message["type"] == "prediction" and np.array(message["frames"]).shape == (25, 22, 3)
                seqs.append(message["seq"])
        assert seqs == [9, 14, 19]


def test_binary_f32_frames(client):
    with client.websocket_connect("/v1/stream") as ws:
        ready = hello(ws, horizon=10, encoding="f32")
        assert ready["encoding"] == "f32" and "binary" in ready
        for seq in range(10):
            ws.send_bytes(struct.pack("<q", seq) + POSES[seq].astype("<f4").tobytes())
        data = ws.receive_bytes()
        seq, latency_ms = struct.unpack_from("<qf", data)
        frames = np.frombuffer(data, "<f4", offset=12).reshape(10, 22, 3)
        assert seq == 9 and latency_ms > 0
    with client.websocket_connect("/v1/stream") as ws:
        hello(ws, horizon=10)
        for seq in range(10):
            ws.send_json({"type": "pose", "seq": seq, "joints": POSES[seq].tolist()})
        np.testing.assert_allclose(frames, ws.receive_json()["frames"], atol=1e-3)


def test_a_pose_of_the_wrong_joint_count_is_refused_in_joints_and_the_stream_goes_on(client):
    """Binary and JSON alike, the error names the joint shapes expected and received, not only a byte count."""
    with client.websocket_connect("/v1/stream") as ws:
        hello(ws, horizon=10, encoding="f32")
        ws.send_bytes(struct.pack("<q", 7) + POSES[0, :18].astype("<f4").tobytes())
        assert ws.receive_json() == {
            "type": "error", "code": "invalid_poses", "seq": 7,
            "message": "a binary pose is 22 joints x 3 float32 (272 bytes with its sequence number); "
                       "got 18 joints' worth (224 bytes)"}
        ws.send_bytes(struct.pack("<q", 8) + POSES[0].astype("<f4").tobytes()[:-2])  # not whole joints
        torn = ws.receive_json()
        assert torn["seq"] == 8 and "22 joints x 3 float32" in torn["message"] and "270 bytes" in torn["message"]
        for seq in range(10):  # nothing was buffered: ten good poses give the first prediction
            ws.send_bytes(struct.pack("<q", seq) + POSES[seq].astype("<f4").tobytes())
        assert struct.unpack_from("<q", ws.receive_bytes()) == (9,)
    for fields, joints, sent in (({}, 22, 21), ({"layout": "h36m32"}, 32, 22)):
        with client.websocket_connect("/v1/stream") as ws:
            hello(ws, horizon=10, **fields)
            ws.send_json({"type": "pose", "seq": 3, "joints": [[0.0, 0.0, 0.0]] * sent})
            error = ws.receive_json()
            assert error["code"] == "invalid_poses" and error["seq"] == 3
            assert f"a pose is {joints} joints x 3" in error["message"], error
            assert f"got {sent} joints ([{sent}][3])" in error["message"], error
            ws.send_json({"type": "pose", "seq": 4, "joints": [[0.0, 0.0]] * joints})
            assert f"[{joints}][3]" in (flat := ws.receive_json()["message"]) and f"got [{joints}][2]" in flat
        with client.websocket_connect("/v1/stream") as ws:
            hello(ws, horizon=10, encoding="f32", **fields)
            ws.send_bytes(struct.pack("<q", 5) + np.zeros((sent, 3), "<f4").tobytes())
            message = ws.receive_json()["message"]
            assert f"{joints} joints x 3 float32 ({8 + 12 * joints} bytes" in message
            assert f"got {sent} joints' worth ({8 + 12 * sent} bytes)" in message


@pytest.mark.parametrize("message, code", [
    ({"type": "pose", "seq": 1, "joints": [[0, 0, 0]] * 21}, "invalid_poses"),
    ({"type": "pose", "seq": 1, "joints": [[1e300, 0, 0]] * 22}, "invalid_poses"),
    ({"type": "pose", "seq": "one", "joints": [[0, 0, 0]] * 22}, "invalid_request"),
    ({"type": "pose", "seq": 2}, "invalid_poses"),
    ({"type": "dance"}, "invalid_request"),
    ([1, 2, 3], "invalid_request"),
    ({"type": "hello", "horizon": 10}, "invalid_request"),
])
def test_bad_messages_get_an_error_and_change_nothing(client, message, code):
    with client.websocket_connect("/v1/stream") as ws:
        session_id = hello(ws, horizon=10)["session_id"]
        ws.send_json({"type": "pose", "seq": 0, "joints": POSES[0].tolist()})
        ws.send_json(message)
        error = ws.receive_json()
        assert error["type"] == "error" and error["code"] == code
        assert client.get(f"/v1/sessions/{session_id}").json()["received"] == 1


def test_hello_errors(client):
    for fields, code in (({"horizon": 99}, "unsupported_horizon"), ({"model": "nope"}, "unknown_model"),
                         ({"every": 0}, "invalid_request"), ({"colour": "red"}, "invalid_request"),
                         ({"encoding": "xml"}, "invalid_request")):
        with client.websocket_connect("/v1/stream") as ws:
            answer = hello(ws, **fields)
            assert answer["type"] == "error" and answer["code"] == code, fields
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "pose", "seq": 0, "joints": POSES[0].tolist()})
        assert ws.receive_json()["code"] == "invalid_request"  # hello first


@pytest.mark.parametrize("send, close_code", [
    (lambda ws: ws.send_text("{not json"), 1007),
    (lambda ws: ws.send_text('{"type": "pose", "seq": 0, "joints": [[NaN, 0, 0]]}'), 1007),  # not JSON
    (lambda ws: ws.send_bytes(b"\x00" * 12), 1003),
    (lambda ws: ws.send_text("[" + "0," * 600_000 + "0]"), 1009),
])
def test_unparseable_or_oversize_frames_close_with_the_proper_code(client, send, close_code):
    with client.websocket_connect("/v1/stream") as ws:
        hello(ws, horizon=10)
        send(ws)
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == close_code


def test_closing_the_stream_frees_its_session(client):
    with client.websocket_connect("/v1/stream") as ws:
        session_id = hello(ws, horizon=10)["session_id"]
        assert client.get(f"/v1/sessions/{session_id}").status_code == 200
    assert client.get(f"/v1/sessions/{session_id}").status_code == 404


def test_api_key_is_required_on_the_stream(models_dir):
    with TestClient(create_app(make_settings(models_dir=models_dir, api_key="s3cret"))) as client:
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"type": "hello", "horizon": 10})
            assert ws.receive_json()["code"] == "unauthorized"
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_json()
            assert closed.value.code == 1008
        with client.websocket_connect("/v1/stream") as ws:
            assert hello(ws, horizon=10, api_key="s3cret")["type"] == "ready"
