"""Angle (exp-map) models served end to end: HTTP, sessions and the stream, in both layouts, with positions by
forward kinematics; answers checked against onnxruntime and the training code's FK directly."""

from __future__ import annotations

import struct

import numpy as np
import onnxruntime
import pytest
from fastapi.testclient import TestClient

from model.kinematics import forward_kinematics
from model.skeleton import H36M, get_angle_nodes
from service.app import create_app
from tests.conftest import make_settings

ANGLES = get_angle_nodes("h36m")
MODEL = "h36m-fresh-expmap-t10"


@pytest.fixture(scope="module")
def client(angle_models_dir):
    with TestClient(create_app(make_settings(models_dir=angle_models_dir))) as test_client:
        yield test_client


def joint_angles(seed: int = 0) -> np.ndarray:
    """(10, 20, 3) exp-maps of the model's joints: a pose plus a smooth drift, within pi."""
    rng = np.random.default_rng(seed)
    return rng.normal(scale=0.3, size=(1, 20, 3)) + rng.normal(scale=0.01, size=(1, 20, 3)) * np.arange(10)[:, None,
                                                                                                            None]


def whole_rows(model_layout: np.ndarray) -> np.ndarray:
    """(T, 20, 3) -> (T, 99) exp-map rows: the joints' rotations in place, everything else zero."""
    rows = np.zeros((len(model_layout), 99))
    for i, joint in enumerate(ANGLES.joints):
        rows[:, 3 + 3 * joint:6 + 3 * joint] = model_layout[:, i]
    return rows


def direct_prediction(models_dir, poses: np.ndarray) -> np.ndarray:
    """The network run by onnxruntime on the moving dims, put back into whole rows (T, 99)."""
    session = onnxruntime.InferenceSession(str(models_dir / f"{MODEL}.onnx"), providers=["CPUExecutionProvider"])
    dims = list(ANGLES.dims)
    future = session.run(None, {"poses": whole_rows(poses)[:, dims][None].astype(np.float32)})[0][0]
    rows = np.zeros((len(future), 99))
    rows[:, dims] = future
    return rows


def predict(client, poses: np.ndarray, **options) -> dict:
    response = client.post("/v1/predict", json={"poses": poses.tolist(), "model": MODEL, **options})
    assert response.status_code == 200, response.text
    return response.json()


def test_models_say_their_representation(client):
    models = {m["name"]: m for m in client.get("/v1/models").json()["models"]}
    assert models[MODEL]["representation"] == "expmap" and models[MODEL]["units"] == "rad"
    assert models[MODEL]["skeleton"]["joint_names"] == [H36M.joint_names[j] for j in ANGLES.joints]
    assert models["h36m-small-t10"]["representation"] == "positions"


def test_the_default_model_stays_a_position_model(client):
    """The angle model's name sorts first; a request without a model name still gets positions."""
    assert client.get("/v1/models").json()["default_by_horizon"]["10"] == "h36m-small-t10"
    response = client.post("/v1/predict", json={"poses": np.zeros((10, 22, 3)).tolist(), "horizon": 10})
    assert response.status_code == 200 and response.json()["model"] == "h36m-small-t10"


def test_model_layout_answers_exp_maps_of_the_model_joints(client, angle_models_dir):
    poses = joint_angles()
    body = predict(client, poses)
    frames = np.array(body["frames"])
    assert body["units"] == "rad" and frames.shape == (10, 20, 3) and "positions" not in body
    expected = direct_prediction(angle_models_dir, poses)
    np.testing.assert_allclose(whole_rows(frames), expected, atol=1e-5)


def test_the_whole_row_layout_in_and_out(client):
    poses = joint_angles(1)
    rows = whole_rows(poses)
    rows[:, :3] = [100.0, 900.0, -50.0]  # root translation and rotation: dropped, as the model frame drops them
    rows[:, 3:6] = [0.2, -0.1, 0.3]
    body = predict(client, rows.reshape(10, 33, 3), layout="h36m_expmap")
    frames = np.array(body["frames"])
    assert frames.shape == (10, 33, 3)
    np.testing.assert_array_equal(frames[:, :2], 0.0)
    np.testing.assert_allclose(frames.reshape(10, 99), whole_rows(np.array(predict(client, poses)["frames"])),
                               atol=1e-6)


@pytest.mark.parametrize("units, per_mm", [("mm", 1.0), ("m", 1e-3)])
def test_positions_come_from_forward_kinematics(client, angle_models_dir, units, per_mm):
    poses = joint_angles(2)
    body = predict(client, poses, output="positions", units=units)
    positions = np.array(body["frames"])
    assert body["units"] == units and positions.shape == (10, 32, 3)
    expected = forward_kinematics(direct_prediction(angle_models_dir, poses), H36M) * per_mm
    np.testing.assert_allclose(positions, expected, atol=1e-3 * per_mm)


def test_output_both_and_batches(client):
    poses = [joint_angles(3), joint_angles(4)]
    both = predict(client, poses[0], output="both")
    assert np.array(both["frames"]).shape == (10, 20, 3) and np.array(both["positions"]).shape == (10, 32, 3)
    np.testing.assert_allclose(both["positions"], predict(client, poses[0], output="positions")["frames"], atol=1e-3)
    response = client.post("/v1/predict/batch", json={"windows": [{"poses": p.tolist()} for p in poses],
                                                      "model": MODEL, "output": "both"})
    batch = response.json()
    assert response.status_code == 200 and np.array(batch["positions"]).shape == (2, 10, 32, 3)
    np.testing.assert_allclose(batch["predictions"][0], both["frames"], atol=1e-6)


def code_of(response) -> str:
    return response.json()["error"]["code"]


@pytest.mark.parametrize("poses, options, expected", [
    (np.zeros((10, 22, 3)), {}, "expected exp-maps of shape [frames][20][3]"),
    (np.full((10, 20, 3), 4.0), {}, "rad long"),  # 6.9 rad: not a wrapped axis-angle vector
    (np.zeros((10, 32, 3)), {"layout": "h36m32"}, "does not fit"),
    (np.zeros((10, 32, 3)), {"layout": "h36m32", "frame": "world"}, "does not fit"),
    (np.zeros((10, 20, 3)), {"uncertainty": 0.9}, "no uncertainty calibration"),
])
def test_bad_angle_requests_get_a_clear_4xx(client, poses, options, expected):
    response = client.post("/v1/predict", json={"poses": poses.tolist(), "model": MODEL, **options})
    assert response.status_code == 422 and expected in response.json()["error"]["message"], response.text


def test_non_finite_exp_maps_are_refused(client):
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "model": MODEL, "encoding": "f32"})
        assert ws.receive_json()["type"] == "ready"
        pose = joint_angles()[0].astype("<f4")
        pose[3, 1] = np.nan
        ws.send_bytes(struct.pack("<q", 7) + pose.tobytes())
        error = ws.receive_json()
        assert error["code"] == "invalid_poses" and error["seq"] == 7 and "NaN" in error["message"]


def test_output_both_is_for_angle_models(client):
    response = client.post("/v1/predict", json={"poses": np.zeros((10, 22, 3)).tolist(), "model": "h36m-small-t10",
                                                "output": "both"})
    assert response.status_code == 422 and code_of(response) == "invalid_poses"


def test_a_session_answers_like_predict(client):
    poses = joint_angles(5)
    created = client.post("/v1/sessions", json={"model": MODEL, "output": "both"}).json()
    session = f"/v1/sessions/{created['session_id']}"
    assert client.post(f"{session}/poses", json={"poses": poses[:4].tolist()}).json()["prediction"] is None
    prediction = client.post(f"{session}/poses", json={"poses": poses[4:].tolist()}).json()["prediction"]
    direct = predict(client, poses, output="both")
    np.testing.assert_allclose(prediction["frames"], direct["frames"], atol=1e-6)
    np.testing.assert_allclose(prediction["positions"], direct["positions"], atol=1e-3)
    assert client.get(session).json()["output"] == "both"


@pytest.mark.parametrize("encoding", ["json", "f32"])
def test_the_stream_sends_exp_maps_and_positions(client, encoding):
    poses = joint_angles(6)
    direct = predict(client, poses, output="both", layout="model")
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "model": MODEL, "output": "both", "encoding": encoding})
        ready = ws.receive_json()
        assert ready["frames_shape"] == [10, 20, 3] and ready["positions_shape"] == [10, 32, 3]
        assert ready["units"] == "rad"
        for seq, pose in enumerate(poses):
            if encoding == "f32":
                ws.send_bytes(struct.pack("<q", seq) + pose.astype("<f4").tobytes())
            else:
                ws.send_json({"type": "pose", "seq": seq, "joints": pose.tolist()})
        if encoding == "f32":
            values = np.frombuffer(ws.receive_bytes(), "<f4", offset=12)
            frames, positions = values[:600].reshape(10, 20, 3), values[600:].reshape(10, 32, 3)
        else:
            message = ws.receive_json()
            frames, positions = np.array(message["frames"]), np.array(message["positions"])
    np.testing.assert_allclose(frames, direct["frames"], atol=1e-5)
    np.testing.assert_allclose(positions, direct["positions"], atol=1e-2)
