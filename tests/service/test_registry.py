import json
import shutil

import pytest

from service.errors import UnknownModel, UnsupportedHorizon
from service.registry import ModelLoadError, ModelRegistry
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


def test_a_corrupt_model_file_is_named(tmp_path, models_dir):
    shutil.copy(next(models_dir.glob("*.onnx")), tmp_path / "good.onnx")
    (tmp_path / "broken.onnx").write_bytes(b"this is not onnx")
    with pytest.raises(ModelLoadError, match="broken.onnx"):
        ModelRegistry.load(make_settings(models_dir=tmp_path))


def test_an_empty_models_folder_is_an_error(tmp_path):
    with pytest.raises(ModelLoadError, match="no \\*.onnx"):
        ModelRegistry.load(make_settings(models_dir=tmp_path))


def test_a_mirror_averaged_model_is_asked_for_by_name_and_never_a_default(tmp_path, models_dir):
    """It runs every window twice; the defaults are what the stream capacity is measured with."""
    pytest.importorskip("onnx", reason="rewriting a card needs the training install")
    from model.export import attach_card

    card = json.loads((models_dir / "h36m-small-t25-mirrored.json").read_text())
    shutil.copy(models_dir / "h36m-small-t25-mirrored.onnx", tmp_path / "first.onnx")
    attach_card(tmp_path / "first.onnx", {**card, "name": "h36m-a-mirrored"})  # sorts before the one-pass model
    for suffix in (".onnx", ".json"):
        shutil.copy(models_dir / f"h36m-small-t25{suffix}", tmp_path)
    registry = ModelRegistry.load(make_settings(models_dir=tmp_path))
    assert registry.models["h36m-a-mirrored"].card.mirror_average
    assert not registry.models["h36m-small-t25"].card.mirror_average
    assert registry.resolve(None, 25).card.name == "h36m-small-t25"
    assert registry.resolve("h36m-a-mirrored", 10).card.name == "h36m-a-mirrored"
