import json
from collections import Counter

import numpy as np
import onnx
import onnxruntime
import pytest
import torch

from model import build_model
from model.export import attach_card, export_onnx, make_card, parity_mm
from model.presets import make_config


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A freshly initialised small model with non-trivial batch-norm statistics, exported."""
    torch.manual_seed(0)
    network = build_model("small", horizon=25)
    network.train()
    with torch.no_grad():  # a few forward passes in train mode give the batch norms real statistics
        for _ in range(3):
            network(torch.randn(64, 10, 66) * 200)
    reference = network.eval()
    path = tmp_path_factory.mktemp("export") / "fresh.onnx"
    export_onnx(network, path)
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in network.modules())  # exporting left it as it was
    state = {"dataset": "h36m", "epoch": 0, "seconds": 0.0, "preset": "small"}
    observed = np.random.default_rng(0).normal(scale=300, size=(9, 10, 66)).astype(np.float32)
    parity = parity_mm(reference, path, observed)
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
