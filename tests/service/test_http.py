import json
import re
import struct
import time

import numpy as np
import pytest

from service.core.frames import Z_UP_TO_Y_UP, PoseFormat
from tests.conftest import metric_value, walking_poses

POSES = walking_poses()


def error_code(response) -> str:
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "details"}
    return body["error"]["code"]


def test_health_and_readiness(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["status"] == "ready"


def test_models_list_every_model_with_its_card(client, registry):
    body = client.get("/v1/models").json()
    assert {m["name"] for m in body["models"]} == set(registry.models)
    for model in body["models"]:
        assert model["input_frames"] == 10 and model["fps"] == 25
        assert model["units"] == {"positions": "mm", "expmap": "rad"}[model["representation"]]
        assert len(model["skeleton"]["joint_names"]) == len(model["skeleton"]["parents"])
        assert model["accuracy"] is not None
        assert model["passes"] == registry.models[model["name"]].card.passes >= 1
    assert set(body["default_by_horizon"]) >= {"10", "25"}
    passes = {m["name"]: m["passes"] for m in body["models"]}
    joined = {m["name"]: m["joined_from"] for m in body["models"]}
    assert passes["h36m-ensemble-t10"] == passes["h36m-small-t25-mirrored"] == 2
    assert body["default_by_horizon"] == {"10": "h36m-small-t10", "25": "h36m-small-t25-joined"}
    untrained = {m["name"]: m["untrained_actions"] for m in body["models"]}
    assert untrained["cmu-small-t10"] == ["washwindow"] and untrained["h36m-small-t10"] == []
    assert passes["h36m-small-t25-joined"] == 2 and joined["h36m-small-t25-joined"].endswith("h36m-small-t10.pt")


def test_a_one_second_answer_opens_with_the_ten_frame_networks_400_ms(client):
    """The 25-frame default is a joined forecast: its first 10 frames are what a 10-frame request gets."""
    ten = client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10}).json()
    second = client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 25}).json()
    assert second["model"] == "h36m-small-t25-joined"
    np.testing.assert_allclose(np.array(second["frames"])[:10], ten["frames"], atol=1e-3)


def test_a_world_frame_one_second_answer_opens_with_the_upright_ten_frame_answer(client, registry):
    """World-frame requests get the upright networks at both horizons; the one-second answer is joined, so its
    first 400 ms (root path included) are what a 10-frame world-frame request gets."""
    assert client.get("/v1/models").json()["world_default_by_horizon"] == {"10": "h36m-upright-t10",
                                                                           "25": "h36m-upright-t25-joined"}
    full = np.zeros((10, 32, 3))
    full[:, list(registry.models["h36m-small-t10"].card.used_joints)] = POSES + [0.0, 900.0, 0.0]
    request = {"poses": full.tolist(), "layout": "h36m32", "frame": "world"}
    ten = client.post("/v1/predict", json=request | {"horizon": 10}).json()
    second = client.post("/v1/predict", json=request | {"horizon": 25}).json()
    assert (ten["model"], second["model"]) == ("h36m-upright-t10", "h36m-upright-t25-joined")
    np.testing.assert_allclose(np.array(second["frames"])[:10], ten["frames"], atol=1e-3)


@pytest.mark.parametrize("horizon", [10, 25])
def test_predict_returns_the_horizon(client, horizon):
    response = client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": horizon})
    assert response.status_code == 200, response.text
    body = response.json()
    assert np.array(body["frames"]).shape == (horizon, 22, 3)
    assert body["horizon"] == horizon and body["fps"] == 25 and body["latency_ms"] > 0
    assert body["model"].startswith("h36m")


def server_timing(response) -> dict[str, float]:
    """Server-Timing's entries, name -> dur (ms)."""
    entries = (entry.strip().split(";dur=") for entry in response.headers["server-timing"].split(","))
    return {name: float(duration) for name, duration in entries}


def test_each_prediction_says_what_the_model_call_took_of_its_latency(client):
    for route, payload in (("/v1/predict", {"poses": POSES.tolist(), "horizon": 25}),
                           ("/v1/predict/batch", {"windows": [{"poses": POSES.tolist()}] * 3, "horizon": 10})):
        response = client.post(route, json=payload)
        timing = server_timing(response)
        assert set(timing) == {"queue", "model", "total"} and timing["total"] == response.json()["latency_ms"]
        assert timing["model"] > 0 and timing["queue"] >= 0
        assert timing["queue"] + timing["model"] < timing["total"]  # parts of the total: one batch, one window
    session = client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"]
    filling = client.post(f"/v1/sessions/{session}/poses", json={"poses": POSES[:9].tolist()})
    assert "server-timing" not in filling.headers  # no prediction yet, nothing to time
    full = client.post(f"/v1/sessions/{session}/poses", json={"poses": POSES[9:].tolist()})
    timing = server_timing(full)
    assert timing["total"] == full.json()["prediction"]["latency_ms"]
    assert 0 < timing["queue"] + timing["model"] < timing["total"]


def test_metres_in_metres_out(client):
    mm = client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10}).json()
    m = client.post("/v1/predict", json={"poses": (POSES / 1000).tolist(), "horizon": 10, "units": "m"}).json()
    np.testing.assert_allclose(np.array(m["frames"]) * 1000, mm["frames"], atol=0.05)


def test_a_z_up_world_request_answers_the_y_up_answer_turned(client, registry):
    card = registry.resolve(None, 10).card
    world = np.zeros((10, 32, 3))
    world[:, list(card.used_joints)] = POSES + np.array([0.0, 900.0, 0.0]) + np.arange(10)[:, None, None] * 15.0
    y_up = {"poses": world.tolist(), "horizon": 10, "layout": "h36m32", "frame": "world", "uncertainty": 0.9}
    z_up = {**y_up, "poses": (world @ Z_UP_TO_Y_UP).tolist(), "up": "z"}
    answers = [client.post("/v1/predict", json=body) for body in (y_up, z_up)]
    assert [a.status_code for a in answers] == [200, 200]
    y_body, z_body = (a.json() for a in answers)
    np.testing.assert_allclose(np.array(z_body["frames"]), np.array(y_body["frames"]) @ Z_UP_TO_Y_UP, atol=0.05)
    np.testing.assert_allclose(z_body["radius"], y_body["radius"], atol=1e-3)
    model_frame = client.post("/v1/predict", json={"poses": POSES.tolist(), "up": "z"})
    assert model_frame.status_code == 422 and error_code(model_frame) == "invalid_poses"


def test_full_tree_layout_in_and_out(client, registry):
    card = registry.resolve(None, 10).card
    full = np.zeros((10, 32, 3))
    full[:, list(card.used_joints)] = POSES
    body = client.post("/v1/predict", json={"poses": full.tolist(), "horizon": 10, "layout": "h36m32"}).json()
    frames = np.array(body["frames"])
    reduced = client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10}).json()
    assert frames.shape == (10, 32, 3)
    np.testing.assert_allclose(frames[:, list(card.used_joints)], reduced["frames"], atol=1e-3)
    for joint, twin in card.twins.items():
        np.testing.assert_array_equal(frames[:, joint], frames[:, twin])


def test_batch_is_one_call_and_equals_single_predictions(client):
    windows = [walking_poses(seed=s) for s in range(3)]
    batch = client.post("/v1/predict/batch", json={"windows": [{"poses": w.tolist()} for w in windows],
                                                   "horizon": 10}).json()
    assert len(batch["predictions"]) == 3
    for window, predicted in zip(windows, batch["predictions"]):
        single = client.post("/v1/predict", json={"poses": window.tolist(), "horizon": 10}).json()
        np.testing.assert_allclose(predicted, single["frames"], atol=1e-3)


@pytest.mark.parametrize("payload, status, code", [
    ({"poses": POSES[:9].tolist()}, 422, "invalid_request"),
    ({"poses": POSES[:, :21].tolist()}, 422, "invalid_poses"),
    ({"poses": [[[float("nan")] * 3] * 22] * 10}, 422, "invalid_poses"),
    ({"poses": (POSES * 1e6).tolist()}, 422, "invalid_poses"),
    ({"poses": POSES.tolist(), "horizon": 99}, 422, "unsupported_horizon"),
    ({"poses": POSES.tolist(), "model": "nope"}, 404, "unknown_model"),
    ({"poses": POSES.tolist(), "colour": "red"}, 422, "invalid_request"),
    ({"poses": "ten poses"}, 422, "invalid_request"),
    ({"poses": POSES.tolist(), "frame": "world"}, 422, "invalid_poses"),
    ({"poses": [[1, 2, 3]] * 10}, 422, "invalid_request"),
])
def test_bad_predictions_get_a_specific_error(client, payload, status, code):
    response = client.post("/v1/predict", json=payload) if "nan" not in str(payload) else client.post(
        "/v1/predict", content=str(payload).replace("nan", "NaN").replace("'", '"'),
        headers={"content-type": "application/json"})
    assert response.status_code == status, response.text
    assert error_code(response) == code
    assert "Traceback" not in response.text and "/" not in response.json()["error"]["message"].replace("/v1", "")


def test_an_unsupported_horizon_of_a_named_model_lists_the_horizons_it_serves(client):
    served = {m["name"]: m["horizons"] for m in client.get("/v1/models").json()["models"]}
    assert served["h36m-small-t10"] == [10] and served["h36m-small-t25"] == [10, 25]
    for name, horizon in (("h36m-small-t10", 25), ("h36m-small-t25", 50)):
        for path, payload in (("/v1/predict", {"poses": POSES.tolist()}), ("/v1/sessions", {})):
            response = client.post(path, json={**payload, "model": name, "horizon": horizon})
            assert response.status_code == 422 and error_code(response) == "unsupported_horizon"
            assert response.json()["error"]["details"] == {"horizons": served[name]}, (name, path)
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "model": "h36m-small-t10", "horizon": 25})
        refused = ws.receive_json()
    assert refused["code"] == "unsupported_horizon" and "predicts 10 frames" in refused["message"]


def test_unknown_routes_and_methods_use_the_error_shape(client):
    assert error_code(client.get("/v1/nothing")) == "not_found"
    assert error_code(client.put("/v1/predict", json={})) == "method_not_allowed"


def chunked(body: bytes, piece: int = 64 * 1024):
    """The body as a generator: httpx sends it with Transfer-Encoding: chunked and no Content-Length."""
    for start in range(0, len(body), piece):
        yield body[start:start + piece]


def test_oversize_bodies_are_refused(client):
    response = client.post("/v1/predict", content=b"[" + b"0," * 600_000 + b"0]",
                           headers={"content-type": "application/json"})
    assert response.status_code == 413 and error_code(response) == "payload_too_large"


def test_oversize_chunked_bodies_are_refused_in_the_same_shape_and_change_nothing(client):
    """No Content-Length to refuse by: the limit is counted as the chunks arrive."""
    json_type = {"content-type": "application/json"}
    by_length = client.post("/v1/predict", content=b"[" + b"0," * 600_000 + b"0]", headers=json_type)
    session_id = client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"]
    client.post(f"/v1/sessions/{session_id}/poses", json={"poses": POSES[:3].tolist()})
    # a well-formed append of 3,000 poses: only its size is wrong
    too_big = ('{"poses": ' + json.dumps(np.repeat(POSES[3:4], 3000, axis=0).round(3).tolist()) + "}").encode()
    assert len(too_big) > client.app.state.settings.max_body_bytes
    for path in ("/v1/predict", f"/v1/sessions/{session_id}/poses"):
        response = client.post(path, content=chunked(too_big), headers=json_type)
        assert response.request.headers["transfer-encoding"] == "chunked"
        assert "content-length" not in response.request.headers
        assert response.status_code == 413, response.text
        assert error_code(response) == "payload_too_large"
        assert response.json() == by_length.json()  # the same body as the Content-Length refusal
    assert client.get(f"/v1/sessions/{session_id}").json()["received"] == 3
    # a chunked body within the limit is read as usual
    window = json.dumps({"poses": POSES.tolist(), "horizon": 10}).encode()
    accepted = client.post("/v1/predict", content=chunked(window, 1000), headers=json_type)
    assert accepted.status_code == 200 and np.array(accepted.json()["frames"]).shape == (10, 22, 3)


def test_session_lifecycle(client):
    created = client.post("/v1/sessions", json={"horizon": 25})
    assert created.status_code == 201
    session_id = created.json()["session_id"]
    assert len(session_id) == 32 and created.json()["ttl_s"] > 0
    first = client.post(f"/v1/sessions/{session_id}/poses", json={"poses": POSES[:4].tolist()}).json()
    assert first == {"buffered": 4, "prediction": None}
    info = client.get(f"/v1/sessions/{session_id}").json()
    assert info["buffered"] == 4 and info["received"] == 4 and info["horizon"] == 25
    second = client.post(f"/v1/sessions/{session_id}/poses", json={"poses": POSES[4:].tolist()}).json()
    assert second["buffered"] == 10 and np.array(second["prediction"]["frames"]).shape == (25, 22, 3)
    assert client.delete(f"/v1/sessions/{session_id}").status_code == 204
    assert error_code(client.get(f"/v1/sessions/{session_id}")) == "unknown_session"
    assert error_code(client.delete(f"/v1/sessions/{session_id}")) == "unknown_session"


def test_bad_poses_leave_the_session_unchanged(client):
    session_id = client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"]
    client.post(f"/v1/sessions/{session_id}/poses", json={"poses": POSES[:3].tolist()})
    for bad in ([POSES[3, :20].tolist()], [[[1e9, 0, 0]] * 22], "pose", []):
        response = client.post(f"/v1/sessions/{session_id}/poses", json={"poses": bad})
        assert response.status_code == 422
    assert client.get(f"/v1/sessions/{session_id}").json()["received"] == 3


def test_the_same_window_gives_the_same_prediction_everywhere(client, registry):
    """/v1/predict == session fed pose by pose == websocket == the predictor called directly."""
    direct_model = registry.resolve(None, 10)
    rows = POSES.reshape(1, 10, -1).astype(np.float32)
    direct = direct_model.predict(rows)[0].reshape(10, 22, 3)

    http = np.array(client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10}).json()["frames"])

    session_id = client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"]
    for pose in POSES:
        answer = client.post(f"/v1/sessions/{session_id}/poses", json={"poses": [pose.tolist()]}).json()
    session = np.array(answer["prediction"]["frames"])

    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "horizon": 10})
        assert ws.receive_json()["type"] == "ready"
        for seq, pose in enumerate(POSES):
            ws.send_json({"type": "pose", "seq": seq, "joints": pose.tolist()})
        message = ws.receive_json()
    stream = np.array(message["frames"])
    assert message["seq"] == 9
    for other in (http, session, stream):
        np.testing.assert_allclose(other, direct, atol=1e-3)


def test_metrics_are_prometheus_text(client):
    client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10})
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "horizon": 10})
        ws.receive_json()
        for seq, pose in enumerate(POSES):
            ws.send_json({"type": "pose", "seq": seq, "joints": pose.tolist()})
        ws.receive_json()
    client.get("/openapi.json")
    client.get("/web/index.html")
    text = client.get("/metrics").text
    model = client.get("/v1/models").json()["default_by_horizon"]["10"]
    assert metric_value(text, "mgcn_requests_total", route="/v1/predict", status="200") >= 1
    assert metric_value(text, "mgcn_request_seconds_count", route="/v1/predict") >= 1
    assert metric_value(text, "mgcn_requests_total", route="/openapi.json", status="200") >= 1  # a route, not
    assert metric_value(text, "mgcn_requests_total", route="/web/{path}", status="200") >= 1  # "unmatched"
    assert metric_value(text, "mgcn_predictions_total", model=model) >= 2  # HTTP and the stream
    for histogram in ("mgcn_inference_seconds", "mgcn_queue_seconds", "mgcn_batch_size"):
        assert metric_value(text, f"{histogram}_count", model=model) >= 2, histogram
    assert metric_value(text, "mgcn_stream_prediction_seconds_count", model=model) >= 1
    assert metric_value(text, "mgcn_stream_messages_total", type="hello") >= 1


def test_metrics_show_the_event_loops_lag_and_cpu_and_count_binary_poses(client):
    """The split an operator needs: the loop's CPU (the service's own work) beside the messages it handled."""
    before = client.get("/metrics").text
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "horizon": 10, "encoding": "f32"})
        ws.receive_json()
        for seq, pose in enumerate(POSES):
            ws.send_bytes(struct.pack("<q", seq) + pose.astype("<f4").tobytes())
        ws.receive_bytes()
    time.sleep(0.6)  # at least two of the monitor's samples
    after = client.get("/metrics").text
    poses = (metric_value(after, "mgcn_stream_messages_total", type="pose")
             - metric_value(before, "mgcn_stream_messages_total", type="pose"))
    assert poses == len(POSES)
    assert metric_value(after, "mgcn_event_loop_lag_seconds_count") > metric_value(
        before, "mgcn_event_loop_lag_seconds_count")
    assert metric_value(after, "mgcn_event_loop_cpu_seconds_total") > metric_value(
        before, "mgcn_event_loop_cpu_seconds_total")


def test_world_frame_requires_a_layout_with_the_root_and_hips(registry):
    card = registry.resolve(None, 10).card
    with pytest.raises(ValueError, match="a layout with the root and hips, e.g. h36m32 or h36m17"):
        PoseFormat(frame="world").check(card)


def test_the_api_docs_work_offline(client):
    page = client.get("/docs")
    assert page.status_code == 200 and "/openapi.json" in page.text
    assets = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert assets and all(a.startswith("/docs-assets/") for a in assets), assets  # nothing from a CDN
    for asset in assets:
        assert client.get(asset).status_code == 200, asset
    assert client.get("/openapi.json").json()["info"]["title"] == "MGCN motion prediction"
