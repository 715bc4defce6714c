import json
from collections import Counter

import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from model.cards import attach_card
from model.export import export_onnx, make_card, parity_error, training_record
from model.presets import make_config
from tests.conftest import BUNDLED_MODELS, fresh_network


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A freshly initialised small model with non-trivial batch-norm statistics, exported."""
    network = reference = fresh_network(25)
    path = tmp_path_factory.mktemp("export") / "fresh.onnx"
    export_onnx(network, path)
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in network.modules())  # exporting left it as it was
    state = {"dataset": "h36m", "epoch": 0, "seconds": 0.0, "preset": "small"}
    observed = np.random.default_rng(0).normal(scale=300, size=(9, 10, 66)).astype(np.float32)
    parity = parity_error(reference, path, observed)
    attach_card(path, make_card("fresh", reference, state, None, parity))
    return path, reference, parity


def test_export_passes_the_full_checker_and_matches_pytorch(exported):
    path, reference, parity = exported
    onnx.checker.check_model(str(path), full_check=True)
    assert parity <= 0.01


def test_the_graph_is_inference_only_with_a_dynamic_batch(exported):
    path, reference, _ = exported
    model = onnx.load(str(path))
    ops = Counter(node.op_type for node in model.graph.node)
    assert "BatchNormalization" not in ops and "Dropout" not in ops
    assert model.opset_import[0].version >= 17
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for batch in (1, 7):
        observed = np.random.default_rng(batch).normal(scale=300, size=(batch, 10, 66)).astype(np.float32)
        future = session.run(None, {"poses": observed})[0]
        with torch.no_grad():
            expected = reference(torch.from_numpy(observed)).numpy()
        assert future.shape == (batch, 25, 66)
        assert np.abs(future - expected).max() <= 0.01


def test_the_card_travels_inside_the_file_and_beside_it(exported):
    path, _, _ = exported
    metadata = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    card = json.loads(metadata["card"])
    assert card == json.loads(path.with_suffix(".json").read_text())
    assert card["horizon"] == 25 and card["input_frames"] == 10 and card["units"] == "mm" and card["fps"] == 25
    assert len(card["skeleton"]["joint_names"]) == 22 == len(card["skeleton"]["parents"])
    assert card["config"] == make_config("small", horizon=25).to_dict()
    assert set(card["skeleton"]["constant_joints_mm"]) == {"0", "1", "6", "11"}


def test_a_fine_tuned_card_counts_the_training_it_started_from(tmp_path):
    first = tmp_path / "first.pt"
    torch.save({"epoch": 17, "seconds": 9000.04, "precision": "bf16", "args": {"lr": 5e-4, "init": None}}, first)
    tail = {"epoch": 1, "seconds": 497.3, "args": {"lr": 3e-5, "init": str(first)}}
    record = training_record(tail)
    assert (record["epochs"], record["wall_time_s"], record["arguments"]["lr"]) == (1, 497.3, 3e-5)
    assert record["fine_tuned_from"] == {"checkpoint": str(first), "epochs": 17, "wall_time_s": 9000.0,
                                         "precision": "bf16", "hardware": record["fine_tuned_from"]["hardware"],
                                         "arguments": {"lr": 5e-4, "init": None}}
    first.unlink()  # a checkpoint no longer at hand is still named
    assert training_record(tail)["fine_tuned_from"] == {"checkpoint": str(first)}
    assert "fine_tuned_from" not in training_record({"epoch": 3, "seconds": 1.0, "args": {"init": None}})


def test_a_card_says_which_subjects_and_actions_its_network_trained_on():
    standard = {"epoch": 1, "seconds": 1.0, "dataset": "h36m", "args": {"init": None}}
    assert training_record(standard)["data"] == {"dataset": "h36m", "folders": ["S1", "S6", "S7", "S8", "S9"],
                                                 "actions": "all"}
    chosen = {**standard, "args": {"init": None, "train_folders": ["S1", "S11"], "actions": ["walking"]}}
    assert training_record(chosen)["data"] == {"dataset": "h36m", "folders": ["S1", "S11"], "actions": ["walking"]}
    for card_path in BUNDLED_MODELS.glob("*.json"):  # every shipped card, each ensemble member, joined network
        card = json.loads(card_path.read_text())
        standard_split = ["train"] if card["dataset"] == "cmu" else ["S1", "S6", "S7", "S8", "S9"]
        if card.get("kind") == "root_path":
            training = card["training"]
            assert training["folders"] == (training["arguments"]["train_folders"] or standard_split)
            continue
        first = [card["joined"]["first_frames"]] if "joined" in card else []
        for record in [card["training"], *card.get("ensemble", []), *first]:
            assert record["data"]["folders"] == (record["arguments"].get("train_folders") or standard_split)


@pytest.mark.slow
def test_every_shipped_card_names_the_actions_its_training_folders_have_no_file_of(data_root, tmp_path):
    import shutil

    from model.cards import main as note_untrained_actions
    from model.data import actions_without_files, get_dataset

    for card_path in BUNDLED_MODELS.glob("*.json"):
        card = json.loads(card_path.read_text())
        data = card["training"].get("data")
        if card.get("kind") == "root_path" or data is None:
            continue
        expected = actions_without_files(get_dataset(card["dataset"]), data["folders"], data_root)
        assert data.get("actions_without_files", []) == expected, card_path.name
    assert json.loads((BUNDLED_MODELS / "cmu-small-t25.json").read_text())["training"]["data"][
        "actions_without_files"] == ["washwindow"]
    for suffix in (".onnx", ".json"):  # the tool writes it into the file's own card, which the service reads
        shutil.copy(BUNDLED_MODELS / f"h36m-small-t10{suffix}", tmp_path / f"model{suffix}")
    note_untrained_actions([str(tmp_path / "model.onnx"), "--data-root", str(data_root)])
    metadata = {p.key: p.value for p in onnx.load(str(tmp_path / "model.onnx")).metadata_props}
    assert json.loads(metadata["card"])["training"]["data"]["actions_without_files"] == []


def test_validation_is_held_out_unless_a_network_trained_on_its_subject():
    from model.cards import validation_held_out
    from model.data import get_dataset

    h36m, cmu = get_dataset("h36m"), get_dataset("cmu")
    assert validation_held_out(h36m, ["S1", "S6", "S7", "S8", "S9"])
    assert not validation_held_out(h36m, ["S1", "S6", "S7", "S8", "S9", "S11"])  # an all-subject fit
    assert validation_held_out(cmu, ["train"])  # CMU validates on files held out of its training folder


@pytest.mark.slow
def test_an_angle_model_exports_with_its_card_validation_and_parity(tmp_path, data_root):
    from model.export import export_checkpoint

    network = fresh_network(10, "expmap")
    checkpoint = tmp_path / "best.pt"
    torch.save({"config": network.config.to_dict(), "dataset": "h36m", "model": network.state_dict(), "epoch": 0,
                "seconds": 0.0, "preset": "small"}, checkpoint)
    path = export_checkpoint(checkpoint, tmp_path / "models", name="angles", data_root=data_root)
    card = json.loads(path.with_suffix(".json").read_text())
    assert card["representation"] == "expmap" and card["units"] == "rad" and "calibration" not in card
    assert card["validation"]["folder"] == "S11" and card["validation"]["held_out"] is True
    assert card["parity_max_abs_rad"] <= 1e-4  # on real S11 windows
    assert len(card["angles"]["dims"]) == 48 and len(card["angles"]["fixed_row"]) == 99
    assert len(card["skeleton"]["offsets_mm"]) == 32 and len(card["skeleton"]["joint_names"]) == 20
    srnn8 = card["validation"]["srnn8"]
    assert set(srnn8["model"]) == {"mae", "mae_wrapped", "fk"}
    assert set(srnn8["zero_velocity"]["mae"]) == {"80", "160", "320", "400"}
    assert all(srnn8["model"]["mae_wrapped"][ms] <= srnn8["model"]["mae"][ms] + 1e-9 for ms in srnn8["model"]["mae"])
    assert 0.2 < srnn8["zero_velocity"]["mae"]["80"] < 0.4  # S11's zero-velocity MAE (reference: 0.31 rad)


@pytest.mark.slow
def test_mgcn_keypoints_refits_the_shipped_cards_keypoint_layout_from_its_training_subjects(tmp_path, data_root):
    import shutil

    from model.keypoints import main as keypoints
    from service.core.card import ModelCard

    for suffix in (".onnx", ".json"):
        shutil.copy(BUNDLED_MODELS / f"h36m-small-t10{suffix}", tmp_path / f"model{suffix}")
    keypoints([str(tmp_path / "model.onnx"), "--data-root", str(data_root)])
    shipped_card = json.loads((BUNDLED_MODELS / "h36m-small-t10.json").read_text())
    shipped = shipped_card["skeleton"]["keypoint_layouts"]
    metadata = {p.key: p.value for p in onnx.load(str(tmp_path / "model.onnx")).metadata_props}
    refitted = json.loads(metadata["card"])["skeleton"]["keypoint_layouts"]
    assert refitted["h36m17"]["fitted_on"]["folders"] == sorted(shipped_card["training"]["data"]["folders"])
    assert refitted["h36m17"]["imputed"] == [4, 5, 9, 10, 21, 22, 29, 30]
    np.testing.assert_allclose(refitted["h36m17"]["weights"], shipped["h36m17"]["weights"], atol=1e-6)
    card = ModelCard.from_json(metadata["card"], tmp_path / "model.onnx")
    assert card.keypoint_layouts["h36m17"].joints[:4] == (0, 1, 2, 3)
