"""The 17 H3.6M keypoints of pose estimators ("layout": "h36m17"), in the model and the world frame, z up or y up."""

import json
from pathlib import Path

import numpy as np
import pytest

from model.data.sequences import Sequence
from model.keypoints import fit_layout
from model.skeleton import H36M
from service.core.card import ModelCard, ModelLoadError
from service.core.frames import Z_UP_TO_Y_UP, PoseFormat, _rot_y, to_model_frame
from service.settings import BUNDLED_MODELS

KEYPOINTS = [0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27]
WORLD = {"layout": "h36m17", "frame": "world", "up": "z", "units": "m"}


def ros_keypoints(world: np.ndarray) -> np.ndarray:
    """Full-tree y-up mm poses as a pose estimator feeding a robot sends them: 17 keypoints, z up, metres."""
    return world[:, KEYPOINTS] @ Z_UP_TO_Y_UP / 1000.0


def with_filled_in_joints(world: np.ndarray, card) -> np.ndarray:
    """The full tree with the toes and hands the service fills in for the window's 17 keypoints."""
    layout = card.keypoint_layouts["h36m17"]
    rows, motion = to_model_frame(world[:, KEYPOINTS], PoseFormat(layout="h36m17", frame="world"), card)
    local = rows.reshape(len(world), card.joints, 3)[:, list(layout.imputed)]
    filled = world.copy()
    filled[:, [card.used_joints[i] for i in layout.imputed]] = (
        np.einsum("njc,ndc->njd", local, _rot_y(motion[:, 3])) + motion[:, None, :3])
    return filled


def test_a_z_up_keypoint_window_in_metres_answers_the_y_up_full_tree_answer(client, registry, world_walk):
    card = registry.resolve(None, 10, world=True).card  # the model that answers both: its keypoint layout fills in
    window = world_walk[:10]
    full = client.post("/v1/predict", json={"poses": with_filled_in_joints(window, card).tolist(), "horizon": 10,
                                            "layout": "h36m32", "frame": "world", "uncertainty": 0.9})
    keypoints = client.post("/v1/predict", json={"poses": ros_keypoints(window).tolist(), "horizon": 10,
                                                 "uncertainty": 0.9, **WORLD})
    assert full.status_code == keypoints.status_code == 200, keypoints.text
    full_body, body = full.json(), keypoints.json()
    assert body["units"] == "m" and np.array(body["frames"]).shape == (10, 17, 3)
    turned_back = np.array(body["frames"]) @ Z_UP_TO_Y_UP.T * 1000
    np.testing.assert_allclose(turned_back, np.array(full_body["frames"])[:, KEYPOINTS], atol=0.05)
    np.testing.assert_allclose(np.array(body["radius"]) * 1000, np.array(full_body["radius"])[:, KEYPOINTS],
                               atol=0.01)
    truth = world_walk[10:20, KEYPOINTS]
    assert np.linalg.norm(turned_back - truth, axis=-1).mean() < 0.6 * np.linalg.norm(
        window[-1:, KEYPOINTS] - truth, axis=-1).mean()  # a forecast, not the last pose held


def test_model_frame_keypoints_take_the_model_joints_they_have(client, registry, world_walk):
    """Root-relative keypoints with the root's rotation removed (the model frame): the answer's 17 keypoints are
    the full-tree answer's for the same window with the filled-in toes and hands."""
    card = registry.resolve(None, 10).card
    rows, _ = to_model_frame(world_walk[:10], PoseFormat(layout="h36m32", frame="world"), card)
    local = np.zeros((10, card.full_tree_joints, 3))
    for joint, position in card.constant_joints_mm.items():
        local[:, joint] = position
    local[:, list(card.used_joints)] = rows.reshape(10, -1, 3)
    sent = local[:, KEYPOINTS]
    answer = client.post("/v1/predict", json={"poses": sent.tolist(), "layout": "h36m17", "horizon": 10}).json()
    filled = with_filled_in_joints(local, card)
    full = client.post("/v1/predict", json={"poses": filled.tolist(), "layout": "h36m32", "horizon": 10}).json()
    np.testing.assert_allclose(answer["frames"], np.array(full["frames"])[:, KEYPOINTS], atol=0.05)
    np.testing.assert_allclose(np.array(answer["frames"])[:, [0, 1, 4]], sent[-1:, [0, 1, 4]].repeat(10, 0), atol=1e-3)


@pytest.mark.parametrize("scale, units", [(1000.0, "m"), (1.0, "mm")])  # mm sent as m; m as mm
def test_keypoints_in_other_units_than_said_are_refused_and_change_nothing(client, world_walk, scale, units):
    """A unit mix-up (mm sent as m, or m as mm) answers 422 with what was expected, on predict and on a session."""
    sent = ros_keypoints(world_walk[:10]) * scale
    wrong = {**WORLD, "units": units}
    response = client.post("/v1/predict", json={"poses": sent.tolist(), **wrong})
    assert response.status_code == 422 and response.json()["error"]["code"] == "invalid_poses"
    message = response.json()["error"]["message"]
    ratio = "1e+03" if units == "m" else "0.001"
    assert f"read in '{units}', the poses' bones are {ratio} times as long as a person's" in message, message
    assert message.endswith(f"are the poses in other units than '{units}'?")
    session = client.post("/v1/sessions", json={"horizon": 10, **wrong}).json()["session_id"]
    right = ros_keypoints(world_walk[:5]) * (1.0 if units == "m" else 1000.0)
    assert client.post(f"/v1/sessions/{session}/poses", json={"poses": right.tolist()}).status_code == 200
    refused = client.post(f"/v1/sessions/{session}/poses", json={"poses": sent[5:].tolist()})
    assert refused.status_code == 422 and client.get(f"/v1/sessions/{session}").json()["received"] == 5


def test_a_stream_of_keypoints_answers_keypoints_and_survives_a_unit_mix_up(client, world_walk):
    sent = ros_keypoints(world_walk)
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "horizon": 10, "uncertainty": 0.9, **WORLD})
        ready = ws.receive_json()
        assert ready["type"] == "ready" and ready["frames_shape"] == [10, 17, 3], ready
        for seq in range(10):
            ws.send_json({"type": "pose", "seq": seq, "joints": sent[seq].tolist()})
        prediction = ws.receive_json()
        assert np.array(prediction["frames"]).shape == (10, 17, 3) and np.array(prediction["radius"]).shape == (10, 17)
        ws.send_json({"type": "pose", "seq": 10, "joints": (sent[10] * 1000).tolist()})
        error = ws.receive_json()
        assert error["type"] == "error" and error["code"] == "invalid_poses" and "other units" in error["message"]
        ws.send_json({"type": "pose", "seq": 11, "joints": sent[10].tolist()})
        assert ws.receive_json()["seq"] == 11


def test_models_list_their_layouts_and_frames(client):
    models = {m["name"]: m for m in client.get("/v1/models").json()["models"]}
    default = models["h36m-small-t10"]
    assert list(default["layouts"]) == ["model", "h36m32", "h36m17"] and default["frames"] == ["model", "world"]
    assert default["layouts"]["h36m17"][:4] == ["hips", "right_hip", "right_knee", "right_ankle"]
    assert len(default["layouts"]["h36m17"]) == 17 and len(default["layouts"]["h36m32"]) == 32
    assert "h36m17" in models["h36m-small-t25-joined"]["layouts"]
    angles = models["h36m-small-expmap-t10"]
    assert list(angles["layouts"]) == ["model", "h36m_expmap"] and angles["frames"] == ["model"]
    assert "h36m17" not in models["h36m-ensemble-t10"]["layouts"]
    refused = client.post("/v1/predict", json={"poses": np.zeros((10, 17, 3)).tolist(), "layout": "h36m17",
                                               "model": "h36m-ensemble-t10"})
    assert refused.status_code == 422 and "layouts: ['model', 'h36m32']" in refused.json()["error"]["message"]


def test_the_fitted_map_recovers_a_linear_relation_and_a_card_refuses_a_malformed_one():
    rng = np.random.default_rng(0)
    used = list(H36M.used_joints)
    present = [j for j in used if j in KEYPOINTS]
    lacking = [j for j in used if j not in KEYPOINTS]
    mixing = rng.normal(scale=0.1, size=(3 * len(present), 3 * len(lacking)))
    frames = np.zeros((400, H36M.num_joints, 3))
    frames[:, present] = rng.normal(scale=300, size=(400, len(present), 3))
    frames[:, lacking] = (frames[:, present].reshape(400, -1) @ mixing + 25.0).reshape(400, len(lacking), 3)
    block = fit_layout(H36M, tuple(KEYPOINTS), [Sequence("S1", "walking", 1, frames.astype(np.float32))])
    assert block["imputed"] == lacking and max(block["fitted_on"]["imputed_error_mm"]) < 0.05
    card = json.loads((BUNDLED_MODELS / "h36m-small-t10.json").read_text())
    card["skeleton"]["keypoint_layouts"] = {"h36m17": block}
    layout = ModelCard.from_dict(card, Path("card")).keypoint_layouts["h36m17"]
    rows = frames[:5, used].astype(np.float64)
    expected = rows[:, list(layout.imputed)].copy()
    rows[:, list(layout.imputed)] = 0.0
    layout.fill(rows)
    np.testing.assert_allclose(rows[:, list(layout.imputed)], expected, atol=0.05)
    card["skeleton"]["keypoint_layouts"]["h36m17"]["weights"] = block["weights"][:-1]
    with pytest.raises(ModelLoadError, match="keypoint weights of shape"):
        ModelCard.from_dict(card, Path("card"))
