"""World-frame answers placed by the shipped root-path model: the answer is the pose network's forecast put on
the root model's path (computed here from the two ONNX graphs directly), sessions and streams agree with the
stateless route, and a root-path file that is not one is refused at start-up."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime
import pytest

from service.core.card import ModelLoadError
from service.core.frames import PoseFormat, relative_path, to_model_frame
from service.runtime.registry import ModelRegistry
from service.settings import BUNDLED_MODELS
from tests.conftest import make_settings

ROOT_PATH = BUNDLED_MODELS / "h36m-root-path.onnx"


@pytest.fixture
def walk(world_walk) -> np.ndarray:
    """10 frames of a walk with the global motion kept: full tree, y up, mm."""
    return world_walk[:10]


def _rot_y(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, 0 * c, s], -1), np.stack([0 * c, 1 + 0 * c, 0 * c], -1),
                     np.stack([-s, 0 * c, c], -1)], -2)


def test_models_name_the_root_path_that_places_their_world_answers(client, registry):
    assert ROOT_PATH.is_file(), "the root-path model ships beside the pose models"
    for model in client.get("/v1/models").json()["models"]:
        card = registry.models[model["name"]].card
        placed = card.representation == "positions"  # each skeleton's root path places its position models
        assert model["world_root_path"] == (f"{card.skeleton}-root-path" if placed else None)


def test_a_world_answer_is_the_forecast_on_the_root_models_path(client, registry, walk):
    card = registry.resolve(None, 25, world=True).card
    body = client.post("/v1/predict", json={"poses": walk.tolist(), "horizon": 25, "layout": "h36m32",
                                            "frame": "world"})
    assert body.status_code == 200
    rows, motion = to_model_frame(walk, PoseFormat(layout="h36m32", frame="world"), card)
    pose_model = onnxruntime.InferenceSession(str(BUNDLED_MODELS / f"{card.name}.onnx"))
    future = pose_model.run(None, {"poses": rows[None]})[0][0].reshape(25, card.joints, 3)
    root_model = onnxruntime.InferenceSession(str(ROOT_PATH))
    observed = relative_path(motion[None], 9).astype(np.float32)
    path = root_model.run(None, {"poses": rows[None], "path": observed})[0][0].astype(np.float64)
    heading = motion[-1, 3] + path[:, 3]  # back to the world: the last observed root, turned by its heading
    root = motion[-1, :3] + np.einsum("fd,cd->fc", path[:, :3], _rot_y(np.array(motion[-1, 3])))
    expected = np.einsum("fjc,fdc->fjd", future, _rot_y(heading)) + root[:, None]
    answer = np.array(body.json()["frames"])
    np.testing.assert_allclose(answer[:, list(card.used_joints)], expected, atol=0.05)
    turned = np.abs(path[:, 3]).max()
    assert np.abs(path[:, :3]).max() > 100 and turned < 1.0  # a walk goes somewhere, without spinning


def test_a_world_session_answers_what_a_stateless_request_does(client, walk):
    stateless = client.post("/v1/predict", json={"poses": walk.tolist(), "horizon": 10, "layout": "h36m32",
                                                 "frame": "world"}).json()
    session = client.post("/v1/sessions", json={"horizon": 10, "layout": "h36m32", "frame": "world"}).json()
    first = client.post(f"/v1/sessions/{session['session_id']}/poses", json={"poses": walk[:4].tolist()})
    assert first.status_code == 200 and first.json()["prediction"] is None  # not a window yet
    answer = client.post(f"/v1/sessions/{session['session_id']}/poses", json={"poses": walk[4:].tolist()}).json()
    np.testing.assert_allclose(answer["prediction"]["frames"], stateless["frames"], atol=1e-3)


def test_a_root_path_file_with_a_wrong_card_is_refused_at_start_up(tmp_path):
    for name in ("h36m-small-t10.onnx", "h36m-small-t10.json"):
        (tmp_path / name).write_bytes((BUNDLED_MODELS / name).read_bytes())
    model = onnx.load(str(ROOT_PATH))
    card = next(p for p in model.metadata_props if p.key == "card")
    card.value = card.value.replace('"mgcn-root-path/1"', '"mgcn-root-path/0"')
    onnx.save(model, str(tmp_path / "h36m-root-path.onnx"))
    with pytest.raises(ModelLoadError, match="invalid root-path card: card format 'mgcn-root-path/0'"):
        ModelRegistry.load(make_settings(models_dir=tmp_path))
