"""The shipped weights forecast what the shipped exports do; checkpoints saved before the network lost its
cancelled biases still score, export and resume; runs of one network average into one."""

import hashlib
import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from model import build_model
from model.checkpoint import (
    average_checkpoints,
    load_checkpoint,
    main,
    save_atomically,
    save_weights,
    torch_predictor,
    without_cancelled_biases,
)
from model.export import parity_error, training_record
from model.training import make_optimizer
from tests.conftest import BUNDLED_MODELS
from tests.model.test_mgcn import observed_poses

REPO = Path(__file__).resolve().parents[2]


# The weights are stored in float16 (half the bytes of a clone), which moves these large random-walk forecasts by
# up to about 2 mm (0.003 rad for the angle model); on S11 it moves the default's MPJPE by 0.01-0.07 mm.
@pytest.mark.parametrize("name, nodes, step, limit", [
    ("h36m-small-t10", 66, 200, 2.5), ("h36m-small-t25", 66, 200, 2.5), ("h36m-small-expmap-t10", 48, 0.05, 0.005),
    ("cmu-small-t10", 75, 200, 2.5)])
def test_the_shipped_weights_forecast_what_the_shipped_export_does(name, nodes, step, limit):
    """checkpoints/NAME.pt is the network of service/models/NAME.onnx, and its card names it by hash."""
    path = REPO / "checkpoints" / f"{name}.pt"
    network, state = load_checkpoint(path)
    assert "optimizer" not in state
    card = json.loads((BUNDLED_MODELS / f"{name}.json").read_text())
    assert card["training"]["weights"]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    observed = np.random.default_rng(0).normal(scale=step, size=(6, 10, nodes)).cumsum(axis=1)
    assert parity_error(network, BUNDLED_MODELS / f"{name}.onnx", observed) < limit


def test_weights_alone_keep_the_network_and_its_record_but_nothing_a_resume_needs(tmp_path):
    run = _run(tmp_path / "run.pt", seed=0)
    state = torch.load(run, weights_only=False)
    state["optimizer"] = {"state": {}, "param_groups": []}
    torch.save(state, run)
    for half in (False, True):
        out = save_weights(run, tmp_path / f"weights-{half}.pt", half=half)
        kept = torch.load(out, weights_only=False)
        assert "optimizer" not in kept and kept["args"] == state["args"]
        assert {v.dtype for v in kept["model"].values() if v.is_floating_point()} == {
            torch.float16 if half else torch.float32}
        widened, _ = load_checkpoint(out)
        for name, value in widened.state_dict().items():
            tolerance = 2e-3 * float(value.abs().max()) + 1e-6 if half else 0.0
            assert (value - state["model"][name].to(value.dtype)).abs().max() <= tolerance


def _cancelled_bias(name: str, weights: dict, generator: torch.Generator) -> tuple[str, torch.Tensor] | None:
    """The bias the old network registered right after this parameter, if any, with a value for it."""
    if name.endswith(".conv.adjacency") and name.replace(".conv.adjacency", ".norm.running_mean") in weights:
        return name.replace("adjacency", "bias"), torch.randn(weights[name.replace("adjacency", "weight")].shape[1],
                                                             generator=generator)
    if ".source_embedding." in name and name.endswith(".4.weight"):
        return name.replace("weight", "bias"), torch.randn(weights[name].shape[0], generator=generator)
    if name.startswith("stm.down.") and name.endswith(".w_out"):  # zero: the real-checkpoint test folds it
        return name.replace("w_out", "b_out"), torch.zeros(weights[name].shape[0], 1)
    return None


def _old_layout(network: torch.nn.Module, optimizer: torch.optim.Optimizer) -> dict:
    """A resumable state as the network of before saved it: each cancelled bias in its place, a graph
    convolution's bias offsetting its batch norm's running mean, and Adam state for every old parameter."""
    generator = torch.Generator().manual_seed(0)
    weights, slots = network.state_dict(), optimizer.state_dict()["state"]
    parameter_index = {name: i for i, (name, _) in enumerate(network.named_parameters())}
    old_weights, old_slots = {}, []
    for name, value in weights.items():
        old_weights[name] = value.clone()
        if name not in parameter_index:
            continue
        old_slots.append(slots[parameter_index[name]])
        cancelled = _cancelled_bias(name, weights, generator)
        if cancelled is not None:
            bias_name, bias = cancelled
            old_weights[bias_name] = bias
            old_slots.append({key: slot if key == "step" else torch.ones(bias.shape)
                              for key, slot in slots[parameter_index[name]].items()})
    for name, bias in list(old_weights.items()):
        if name.endswith(".conv.bias"):
            mean = name.replace(".conv.bias", ".norm.running_mean")
            old_weights[mean] = (weights[mean].view(-1, bias.numel()) + bias).reshape(-1)
    group = optimizer.state_dict()["param_groups"][0]
    return {"model": old_weights, "training_model": old_weights,
            "optimizer": {"state": dict(enumerate(old_slots)),
                          "param_groups": [{**group, "params": list(range(len(old_slots)))}]}}


def test_an_old_layout_resumable_state_comes_back_as_it_was_before_the_biases_went_in():
    torch.manual_seed(0)
    network = build_model("small").train()
    optimizer = make_optimizer(network, 1e-3)
    network.forward_sequence(observed_poses(8)).square().mean().backward()
    optimizer.step()
    old = _old_layout(network, optimizer)
    assert len(old["optimizer"]["state"]) > len(optimizer.state_dict()["state"])

    upgraded = without_cancelled_biases(network, old)
    for key in ("model", "training_model"):
        assert upgraded[key].keys() == network.state_dict().keys()
        for name, value in network.state_dict().items():
            torch.testing.assert_close(upgraded[key][name], value, msg=name)
    resumed = make_optimizer(network, 1e-3)
    resumed.load_state_dict(upgraded["optimizer"])
    for parameter in network.parameters():
        for key, slot in optimizer.state[parameter].items():
            assert torch.equal(resumed.state[parameter][key], slot)


def test_a_checkpoint_in_todays_layout_is_left_as_it_is():
    network = build_model("small")
    state = {"model": network.state_dict()}
    assert without_cancelled_biases(network, state) is state


def _run(path: Path, seed: int, **config) -> Path:
    """A checkpoint of a freshly initialised `small` network, as mgcn-train saves one (its own seed's weights)."""
    torch.manual_seed(seed)
    network = build_model("small", **config)
    for parameter in network.parameters():  # a trained network's weights differ from their initial values
        parameter.data.add_(0.01 * torch.randn_like(parameter))
    torch.save({"config": network.config.to_dict(), "dataset": "h36m", "preset": "small", "model": network.state_dict(),
                "epoch": 1, "seconds": 1.0, "args": {"seed": seed}, "val_mpjpe_mm": 50.0 + seed}, path)
    return path


@pytest.fixture
def two_runs(tmp_path) -> list[Path]:
    return [_run(tmp_path / f"run{seed}.pt", seed) for seed in (0, 1)]


def test_averaged_runs_hold_the_mean_of_their_weights_and_forecast_between_them(tmp_path, two_runs):
    soup, _ = load_checkpoint(average_checkpoints(two_runs, tmp_path / "soup.pt"))
    runs = [load_checkpoint(path)[0] for path in two_runs]
    for name, value in soup.state_dict().items():
        if value.is_floating_point():
            torch.testing.assert_close(value, (runs[0].state_dict()[name] + runs[1].state_dict()[name]) / 2)
    observed = np.random.default_rng(0).normal(scale=200, size=(4, 10, 66)).cumsum(axis=1).astype(np.float32)
    forecasts = [torch_predictor(model, torch.device("cpu"))(observed) for model in (*runs, soup)]
    assert not np.allclose(forecasts[0], forecasts[1])  # two different runs, so the mean is not one of them
    assert np.abs(forecasts[2] - (forecasts[0] + forecasts[1]) / 2).max() < np.abs(forecasts[0] - forecasts[1]).max()


def test_a_run_averaged_with_itself_forecasts_what_it_does(tmp_path, two_runs):
    run, _ = load_checkpoint(two_runs[0])
    soup, state = load_checkpoint(average_checkpoints([two_runs[0], two_runs[0]], tmp_path / "soup.pt"))
    observed = np.random.default_rng(1).normal(scale=200, size=(3, 10, 66)).cumsum(axis=1).astype(np.float32)
    predict = [torch_predictor(model, torch.device("cpu")) for model in (run, soup)]
    np.testing.assert_allclose(predict[1](observed), predict[0](observed), atol=1e-4)
    assert state["averaged_from"] == [str(two_runs[0])] * 2


def test_an_average_keeps_no_members_training_record_and_its_card_names_each_members(tmp_path, two_runs):
    """A member's epoch, wall time and validation score describe that run, not the average of runs."""
    soup = average_checkpoints(two_runs, tmp_path / "soup.pt")
    _, state = load_checkpoint(soup)
    assert not {"epoch", "seconds", "args", "val_mpjpe_mm", "optimizer"} & state.keys()
    members = [torch.load(path, map_location="cpu", weights_only=False) for path in two_runs]
    assert training_record(state) == {"averaged_from": [{"checkpoint": str(path), **training_record(member)}
                                                        for path, member in zip(two_runs, members)]}


def test_runs_of_different_networks_do_not_average_and_nothing_is_written(tmp_path, capsys, two_runs):
    out = tmp_path / "soup.pt"
    wider = _run(tmp_path / "wider.pt", 2, feature_dim=96)
    with pytest.raises(SystemExit):
        main(["average", str(two_runs[0]), str(wider), "--out", str(out)])
    assert "different networks" in capsys.readouterr().err
    assert not out.exists()


def test_runs_that_differ_only_in_dropout_average(tmp_path):
    """Dropout has no weights, so runs that differ only in it are one network."""
    twins = [_run(tmp_path / f"twin{seed}.pt", seed, horizon=25, dropout=dropout)
             for seed, dropout in ((0, 0.1), (1, 0.15))]
    assert load_checkpoint(twins[0])[0].config.dropout != load_checkpoint(twins[1])[0].config.dropout
    soup, _ = load_checkpoint(average_checkpoints(twins, tmp_path / "soup.pt"))
    assert soup.config.horizon == 25


def test_a_save_that_fails_midway_leaves_the_previous_checkpoint_whole(tmp_path):
    last = tmp_path / "run" / "last.pt"
    save_atomically({"step": 1, "weights": torch.ones(3)}, last)
    with pytest.raises((AttributeError, TypeError, pickle.PicklingError)):
        save_atomically({"step": 2, "weights": torch.zeros(3), "unpicklable": lambda: None}, last)
    kept = torch.load(last, weights_only=False)
    assert kept["step"] == 1 and torch.equal(kept["weights"], torch.ones(3))
    assert sorted(p.name for p in last.parent.iterdir()) == ["last.pt"]  # no partial file left behind
    save_atomically({"step": 2}, last)
    assert torch.load(last, weights_only=False) == {"step": 2}
