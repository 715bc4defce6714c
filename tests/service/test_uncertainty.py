"""Radii from the card's calibration: the numpy computation, and the round trip over HTTP, sessions,
batches and both websocket encodings."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from service.core.errors import UnsupportedUncertainty
from service.core.uncertainty import Calibration, Levels
from tests.conftest import walking_poses

POSES = walking_poses()


def calibration() -> Calibration:
    quantiles = np.stack([np.full((3, 2), level) for level in (1.0, 2.0, 4.0)])
    return Calibration(Levels(np.array([0.5, 0.8, 0.9]), quantiles, np.array([0.0, 0.5, 1.0])), world=None,
                       floor_mm=1.0, speed_steps=2)


def test_radii_interpolate_between_levels_and_follow_speed():
    still = np.zeros((1, 10, 6))
    moving = np.zeros((1, 10, 6))
    moving[0, :, 0] = 3.0 * np.arange(10)  # joint 0 moves 3 mm a frame: scale 3 + 1 = 4
    np.testing.assert_allclose(calibration().radii(still, 0.8, 3)[0], 2.0)
    np.testing.assert_allclose(calibration().radii(still, 0.85, 3)[0], 3.0)  # halfway from 2 to 4
    radius = calibration().radii(moving, 0.5, 3)[0]
    np.testing.assert_allclose(radius[:, 0], [1.0, 2.0, 4.0])  # 4 ** strength, per future frame
    np.testing.assert_allclose(radius[:, 1], 1.0)
    with pytest.raises(UnsupportedUncertainty) as outside:
        calibration().radii(still, 0.95, 3)
    assert outside.value.details["range"] == [0.5, 0.9]
    with pytest.raises(UnsupportedUncertainty, match="model frame only"):
        calibration().check(0.8, world=True)


def test_http_predict_batch_and_models_carry_radii(client, registry):
    models = {m["name"]: m for m in client.get("/v1/models").json()["models"]}
    assert models["h36m-small-t10"]["uncertainty_levels"] == [0.5, 0.8, 0.9, 0.95, 0.99]
    plain = client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10}).json()
    answer = client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10, "uncertainty": 0.9}).json()
    assert answer["frames"] == plain["frames"] and "radius" not in plain
    radius = np.array(answer["radius"])
    expected = registry.models["h36m-small-t10"].card.calibration.radii(
        POSES.reshape(1, 10, -1).astype(np.float32), 0.9, 10)[0]
    np.testing.assert_allclose(radius, expected, rtol=1e-5)
    wider = np.array(client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10,
                                                      "uncertainty": 0.95}).json()["radius"])
    assert radius.shape == (10, 22) and np.all(radius > 0) and np.all(wider >= radius)
    metres = client.post("/v1/predict", json={"poses": (POSES / 1000).tolist(), "horizon": 10, "units": "m",
                                              "uncertainty": 0.9}).json()
    np.testing.assert_allclose(np.array(metres["radius"]) * 1000, radius, rtol=1e-4)
    batch = client.post("/v1/predict/batch", json={"windows": [{"poses": POSES.tolist()}] * 2, "horizon": 10,
                                                   "uncertainty": 0.9}).json()
    assert len(batch["radii"]) == 2 and np.allclose(batch["radii"][1], radius, rtol=1e-5)


def test_full_tree_radii_are_zero_where_the_model_frame_is_exact(client, registry):
    card = registry.models["h36m-small-t10"].card
    full = np.zeros((10, 32, 3))
    full[:, list(card.used_joints)] = POSES
    answer = client.post("/v1/predict", json={"poses": full.tolist(), "horizon": 10, "layout": "h36m32",
                                              "uncertainty": 0.9}).json()
    radius = np.array(answer["radius"])
    assert radius.shape == (10, 32)
    assert np.all(radius[:, list(card.constant_joints_mm)] == 0)
    for joint, twin in card.twins.items():
        np.testing.assert_array_equal(radius[:, joint], radius[:, twin])


@pytest.mark.parametrize("body, code", [({"uncertainty": 0.3}, "unsupported_uncertainty"),
                                        ({"uncertainty": 1.5}, "invalid_request")])
def test_uncertainty_outside_what_is_calibrated_is_refused_with_the_range(client, body, code):
    answer = client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10, **body})
    assert answer.status_code == 422 and answer.json()["error"]["code"] == code
    if body["uncertainty"] == 0.3:
        assert answer.json()["error"]["details"]["range"] == [0.5, 0.99]


def test_sessions_and_both_stream_encodings_carry_radii(client):
    session = client.post("/v1/sessions", json={"horizon": 10, "uncertainty": 0.9}).json()["session_id"]
    pushed = client.post(f"/v1/sessions/{session}/poses", json={"poses": POSES.tolist()}).json()
    direct = client.post("/v1/predict", json={"poses": POSES.tolist(), "horizon": 10, "uncertainty": 0.9}).json()
    np.testing.assert_allclose(pushed["prediction"]["radius"], direct["radius"], rtol=1e-5)
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "horizon": 10, "uncertainty": 0.9})
        ready = ws.receive_json()
        assert ready["radius_shape"] == [10, 22] and ready["uncertainty"] == 0.9
        for seq, pose in enumerate(POSES):
            ws.send_json({"type": "pose", "seq": seq, "joints": pose.tolist()})
        np.testing.assert_allclose(ws.receive_json()["radius"], direct["radius"], rtol=1e-5)
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "horizon": 10, "uncertainty": 0.9, "encoding": "f32"})
        assert "radius_shape" in ws.receive_json()["binary"]["prediction"]
        for seq, pose in enumerate(POSES):
            ws.send_bytes(struct.pack("<q", seq) + pose.astype("<f4").tobytes())
        message = ws.receive_bytes()
        assert len(message) == 12 + 4 * (10 * 22 * 3 + 10 * 22) + 4 * 10 + 4 * 10  # + coverage and scored
        radius = np.frombuffer(message, "<f4", 220, offset=12 + 4 * 660).reshape(10, 22)
        np.testing.assert_allclose(radius, direct["radius"], rtol=1e-5)  # nothing scored yet: the static radii
        assert np.isnan(np.frombuffer(message, "<f4", 10, 12 + 4 * 880)).all()
        assert not np.frombuffer(message, "<u4", 10, 12 + 4 * 890).any()


def test_world_frame_radii_cover_the_whole_tree_and_grow_with_root_motion(client, registry):
    card = registry.models["h36m-small-t10"].card
    local = np.zeros((10, 32, 3))
    local[:, list(card.used_joints)] = POSES
    hips = np.array(card.hips)
    local[:, hips[1]] = [120.0, 0, 0]  # the hips' direction sets the heading: facing along z
    local[:, hips[0]] = [-120.0, 0, 0]

    def radius(walk_mm_per_frame: float) -> np.ndarray:
        world = local + np.array([walk_mm_per_frame, 0, 0]) * np.arange(10)[:, None, None]
        answer = client.post("/v1/predict", json={"poses": world.tolist(), "horizon": 10, "layout": "h36m32",
                                                  "frame": "world", "uncertainty": 0.9})
        assert answer.status_code == 200, answer.text
        return np.array(answer.json()["radius"])

    standing, walking = radius(0.0), radius(40.0)
    assert standing.shape == (10, 32) and np.all(standing > 0)  # the root moves too: no joint is exact
    assert np.all(walking > standing)  # the root extrapolation's error grows with the root's speed
