import json
import shutil

import numpy as np
import pytest

from service.core.card import ModelLoadError
from service.core.errors import UnknownModel, UnsupportedHorizon
from service.runtime.registry import ModelRegistry
from tests.conftest import make_settings


def test_bundled_models_load_with_defaults_per_horizon(registry):
    assert registry.horizons() == [10, 25]
    assert registry.resolve(None, 10).card.horizon == 10
    assert registry.resolve(None, 25).card.skeleton == "h36m"
    assert registry.resolve("cmu-small-t25", 10).card.horizon == 25  # a longer model serves a shorter horizon
    with pytest.raises(UnknownModel) as unknown:
        registry.resolve("nope", 10)
    assert unknown.value.details == {"models": sorted(registry.models)}
    with pytest.raises(UnsupportedHorizon, match="predicts 10 frames"):
        registry.resolve(registry.resolve(None, 10).card.name, 25)


def test_an_unsupported_horizon_of_a_named_model_lists_that_models_horizons(registry):
    """What the named model can serve (/v1/models' horizons of it), not every horizon of the service."""
    assert registry.horizons() == [10, 25]
    for name, horizon, serves in (("h36m-small-t10", 25, [10]), ("cmu-small-t10", 11, [10]),
                                  ("h36m-small-t25", 26, [10, 25])):
        with pytest.raises(UnsupportedHorizon) as refused:
            registry.resolve(name, horizon)
        assert refused.value.details == {"horizons": serves}, name
        assert registry.horizons_of(registry.models[name]) == serves
    with pytest.raises(UnsupportedHorizon) as no_model:  # no model named: the service's horizons
        registry.resolve(None, 99)
    assert no_model.value.details == {"horizons": [10, 25]}


def test_a_corrupt_model_file_is_named(tmp_path, models_dir):
    shutil.copy(next(models_dir.glob("*.onnx")), tmp_path / "good.onnx")
    (tmp_path / "broken.onnx").write_bytes(b"this is not onnx")
    with pytest.raises(ModelLoadError, match="broken.onnx"):
        ModelRegistry.load(make_settings(models_dir=tmp_path))


def test_an_empty_models_folder_is_an_error(tmp_path):
    with pytest.raises(ModelLoadError, match="no \\*.onnx"):
        ModelRegistry.load(make_settings(models_dir=tmp_path))


@pytest.mark.parametrize("several_passes", [{}, {"mirror_average": False, "passes": 3}],
                         ids=["mirrored card without passes", "ensemble card"])
def test_a_model_of_several_passes_is_asked_for_by_name_and_never_a_default(tmp_path, models_dir, several_passes):
    """It runs every window more than once; the defaults are what the stream capacity is measured with. Cards
    written before `passes` existed count a mirror-averaged model as two."""
    pytest.importorskip("onnx", reason="rewriting a card needs the training install")
    from model.cards import attach_card

    card = {k: v for k, v in json.loads((models_dir / "h36m-small-t25-mirrored.json").read_text()).items()
            if k != "passes"}
    shutil.copy(models_dir / "h36m-small-t25-mirrored.onnx", tmp_path / "first.onnx")
    # the name sorts before the one-pass model's
    attach_card(tmp_path / "first.onnx", {**card, "name": "h36m-a-several", **several_passes})
    for suffix in (".onnx", ".json"):
        shutil.copy(models_dir / f"h36m-small-t25{suffix}", tmp_path)
    registry = ModelRegistry.load(make_settings(models_dir=tmp_path))
    assert registry.models["h36m-a-several"].card.passes == several_passes.get("passes", 2)
    assert registry.models["h36m-small-t25"].card.passes == 1
    assert registry.resolve(None, 25).card.name == "h36m-small-t25"
    assert registry.resolve("h36m-a-several", 10).card.name == "h36m-a-several"


def test_an_upright_model_of_another_skeleton_is_never_a_world_frame_default(tmp_path, models_dir):
    """CMU's upright networks are asked for by name: a Human3.6M horizon without an upright model of its own
    keeps its model-frame default for world-frame requests."""
    for name in ("h36m-small-t10", "h36m-small-t25", "cmu-upright-t25"):
        shutil.copy(models_dir / f"{name}.onnx", tmp_path)
    registry = ModelRegistry.load(make_settings(models_dir=tmp_path))
    assert registry.world_defaults() == {10: "h36m-small-t10", 25: "h36m-small-t25"}
    assert registry.resolve("cmu-upright-t25", 25, world=True).card.name == "cmu-upright-t25"


def _with_card(source, target, name: str, **fields) -> None:
    """A copy of a model file whose card is changed: how a model of another frame is routed, not what it predicts."""
    import onnx

    model = onnx.load(str(source))
    entry = next(p for p in model.metadata_props if p.key == "card")
    card = json.loads(entry.value) | {"name": name, **fields}
    entry.value = json.dumps(card)
    for p in model.metadata_props:
        if p.key == "name":
            p.value = name
    onnx.save(model, str(target))


def test_world_frame_requests_get_the_upright_default_and_model_frame_ones_the_model_frame_default(tmp_path,
                                                                                                   models_dir):
    from fastapi.testclient import TestClient

    from service.app import create_app
    from tests.conftest import walking_poses

    shutil.copy(models_dir / "h36m-small-t10.onnx", tmp_path / "h36m-small-t10.onnx")
    _with_card(models_dir / "h36m-small-t10.onnx", tmp_path / "h36m-upright-t10.onnx", "h36m-upright-t10",
               pose_frame="upright")
    registry = ModelRegistry.load(make_settings(models_dir=tmp_path))
    assert registry.resolve(None, 10).card.name == "h36m-small-t10"
    assert registry.resolve(None, 10, world=True).card.name == "h36m-upright-t10"
    assert registry.resolve("h36m-small-t10", 10, world=True).card.name == "h36m-small-t10"  # named wins
    full = np.zeros((10, 32, 3))
    full[:, list(registry.models["h36m-small-t10"].card.used_joints)] = walking_poses() + [0.0, 900.0, 0.0]
    with TestClient(create_app(make_settings(models_dir=tmp_path))) as client:
        listed = client.get("/v1/models").json()
        assert listed["default_by_horizon"] == {"10": "h36m-small-t10"}
        assert listed["world_default_by_horizon"] == {"10": "h36m-upright-t10"}
        assert {m["name"]: m["pose_frame"] for m in listed["models"]} == {"h36m-small-t10": "model",
                                                                          "h36m-upright-t10": "upright"}
        world = client.post("/v1/predict", json={"poses": full.tolist(), "layout": "h36m32", "frame": "world"})
        model = client.post("/v1/predict", json={"poses": walking_poses().tolist()})
        assert world.json()["model"] == "h36m-upright-t10" and model.json()["model"] == "h36m-small-t10"
        session = client.post("/v1/sessions", json={"layout": "h36m32", "frame": "world"}).json()
        assert session["model"] == "h36m-upright-t10"


def test_a_card_of_an_unknown_pose_frame_is_refused(tmp_path, models_dir):
    _with_card(models_dir / "h36m-small-t10.onnx", tmp_path / "odd.onnx", "odd", pose_frame="sideways")
    with pytest.raises(ModelLoadError, match="pose_frame 'sideways'"):
        ModelRegistry.load(make_settings(models_dir=tmp_path))
