"""mgcn-export: a trained checkpoint -> the ONNX file and model card the service runs."""

from __future__ import annotations

import argparse
import copy
import hashlib
import io
import json
import platform
from pathlib import Path

import numpy as np
import onnxruntime
import torch
from torch import nn

from model.calibration import calibrate_predictor, calibrate_world
from model.cards import attach_card, note_untrained_actions, validation_held_out
from model.checkpoint import load_checkpoint, torch_predictor
from model.data import DatasetSpec, Sequence, default_data_root, get_dataset, load_split
from model.data.sequences import Representation
from model.ensemble import EnsembleAveraged
from model.evaluation import evaluate, scorer
from model.joined import BLEND_FRAMES, JoinedForecast
from model.keypoints import fit_layouts, training_sequences
from model.kinematics import forward_kinematics
from model.metrics import FPS
from model.mgcn import MGCN, GraphConvLayer, node_layout
from model.mirror import MirrorAveraged
from model.skeleton import get_angle_nodes, get_skeleton
from model.windows import INPUT_FRAMES
from service.core.card import REPRESENTATION_UNITS as UNITS

OPSET = 17
# onnxruntime against PyTorch, most over real windows: float32 rounding through ~100 layers (batch norms folded)
# reaches about 1e-5 of a metre; anything near a millimetre (or 1e-4 rad, the angle models' bound) is a wrong graph
PARITY_LIMIT = {"positions": 0.05, "expmap": 1e-4}
MAX_ROTATION_RAD = 2 * np.pi  # the exp-map files hold wrapped axis-angle vectors (norm <= pi)
Network = MGCN | MirrorAveraged | EnsembleAveraged | JoinedForecast  # ... a mirror average, an ensemble, a join


def forward_passes(network: Network) -> int:
    """How many network passes one window costs: what the registry ranks a horizon's default by."""
    if isinstance(network, MirrorAveraged):
        return 2 * forward_passes(network.network)
    if isinstance(network, EnsembleAveraged):
        return sum(forward_passes(member) for member in network.networks)
    if isinstance(network, JoinedForecast):
        return forward_passes(network.short) + forward_passes(network.long)
    return 1


class FoldedNorm(nn.Module):
    """Inference-time batch norm as one per-(node, feature) scale and shift."""

    def __init__(self, scale: torch.Tensor, shift: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("scale", scale)
        self.register_buffer("shift", shift)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.shift


def _fold_norm(layer: GraphConvLayer) -> None:
    """Replaces a layer's batch norm by its running-statistics affine map."""
    norm = layer.norm
    features = layer.conv.weight.shape[1]
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
    shift = norm.bias - norm.running_mean * scale
    layer.norm = FoldedNorm(scale.detach().view(-1, features).clone(), shift.detach().view(-1, features).clone())


def fold_batch_norms(network: Network) -> Network:
    """The inference form of a network, as a copy: batch norms folded into scale-and-shift constants."""
    folded = copy.deepcopy(network).eval()
    for layer in folded.modules():
        if isinstance(layer, GraphConvLayer):
            _fold_norm(layer)
    return folded


def export_onnx(network: Network, path: Path) -> None:
    """The inference graph (batch norms folded, dropout gone) with a dynamic batch axis; `network` is untouched."""
    network = fold_batch_norms(network)
    config = network.config
    nodes = node_layout(get_skeleton(config.skeleton), config.representation).nodes
    example = torch.zeros(2, config.input_frames, nodes)
    torch.onnx.export(
        network, (example,), str(path), input_names=["poses"], output_names=["future"],
        dynamic_axes={"poses": {0: "batch"}, "future": {0: "batch"}}, opset_version=OPSET,
        do_constant_folding=True, dynamo=False,
    )


def parity_error(network: Network, path: Path, observed: np.ndarray) -> float:
    """Largest |onnxruntime - PyTorch eval()| over the given windows, in the network's units."""
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ours = session.run(None, {"poses": observed.astype(np.float32)})[0]
    with torch.no_grad():
        theirs = network(torch.from_numpy(observed).float()).numpy()
    return float(np.abs(ours - theirs).max())


def _constant_joints_mm(skeleton) -> dict[str, list[float]]:
    """Where the joints the model does not predict sit once global motion is removed (the rest pose)."""
    rest = forward_kinematics(np.zeros((1, skeleton.values_per_frame)), skeleton)[0]
    return {str(j): [round(float(v), 4) for v in rest[j]] for j in skeleton.constant_joints}


def _skeleton_block(skeleton, representation: Representation) -> dict:
    """The tree the service needs: a position model's used joints, twins and rest-pose joints, or an angle
    model's rotating joints; the full tree with its bone offsets for forward kinematics either way."""
    block = {"name": skeleton.name, "full_tree_joints": skeleton.num_joints,
             "full_tree_names": list(skeleton.joint_names), "full_tree_parents": list(skeleton.parents),
             "offsets_mm": np.round(skeleton.offsets_mm, 6).tolist(), "hips": list(skeleton.hips)}
    if representation == "positions":
        return block | {"joint_names": skeleton.used_names(), "parents": skeleton.used_parents(),
                        "used_joints": list(skeleton.used_joints),
                        "twins": {str(k): v for k, v in skeleton.twins.items()},
                        "constant_joints_mm": _constant_joints_mm(skeleton)}
    joints = get_angle_nodes(skeleton.name).joints
    return block | {"joint_names": [skeleton.joint_names[j] for j in joints],
                    "parents": skeleton.parents_within(joints), "used_joints": list(joints), "twins": {},
                    "constant_joints_mm": {}}


def _angles_block(skeleton) -> dict:
    """Which row columns an angle model predicts; the rest hold zero, as the training data does there (global
    translation and rotation removed, the other dims constant at zero: checked by the data tests)."""
    return {"dims": list(get_angle_nodes(skeleton.name).dims), "fixed_row": [0.0] * skeleton.values_per_frame,
            "max_rotation_rad": MAX_ROTATION_RAD}


def training_record(state: dict) -> dict:
    """A checkpoint's training as its card states it. A fine-tuned run (--init) nests the record of the run it
    started from, and a weight average (`mgcn-checkpoint average`) the record of each run it averages, as far
    back as those checkpoints are at hand, so the card accounts for all of the model's training and not only
    its last stage."""
    if "averaged_from" in state:
        return {"averaged_from": [_earlier_record(path) for path in state["averaged_from"]]}
    arguments = state.get("args", {})
    record = {"epochs": state["epoch"], "wall_time_s": round(state["seconds"], 1),
              "precision": state.get("precision", "fp32"),
              "hardware": state.get("hardware", platform.machine()), "arguments": arguments}
    if "dataset" in state:
        record["data"] = training_data(state)
    if arguments.get("init"):
        record["fine_tuned_from"] = _earlier_record(arguments["init"])
    return record


def training_data(state: dict) -> dict:
    """What a run trained on: its dataset, the folders (Human3.6M: subjects) and the actions."""
    arguments = state.get("args", {})
    folders = arguments.get("train_folders") or list(get_dataset(state["dataset"]).splits["train"])
    return {"dataset": state["dataset"], "folders": list(folders), "actions": arguments.get("actions") or "all"}


LOG_TAIL_LINES = 3


def weights_record(checkpoint: Path) -> dict:
    """Which weights a card's network is: the file, its sha256 and precision, and the last lines of the run's log."""
    log = checkpoint.with_name("log.jsonl")
    data = checkpoint.read_bytes()  # read once: hashed, and loaded for the weights' precision
    weights = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)["model"].values()
    precision = "float16" if any(w.dtype == torch.float16 for w in weights) else "float32"
    tail = [json.loads(line) for line in log.read_text().splitlines()[-LOG_TAIL_LINES:]] if log.is_file() else []
    return {"file": str(checkpoint), "sha256": hashlib.sha256(data).hexdigest(), "precision": precision,
            "log_tail": tail}


def _earlier_record(checkpoint: str) -> dict:
    """The training record of a checkpoint a model came from; only its name where it is no longer at hand."""
    path = Path(checkpoint)
    earlier = training_record(torch.load(path, map_location="cpu", weights_only=False)) if path.is_file() else {}
    return {"checkpoint": str(checkpoint), **earlier}


def make_card(name: str, network: Network, state: dict, validation: dict | None, parity: float) -> dict:
    config = network.config
    skeleton = get_skeleton(config.skeleton)
    representation = config.representation
    angles = {"angles": _angles_block(skeleton)} if representation == "expmap" else {}
    return {
        "name": name,
        "format": "mgcn-onnx/1",
        "representation": representation,
        "skeleton": _skeleton_block(skeleton, representation),
        **angles,
        "input_frames": config.input_frames,
        "horizon": config.horizon,
        "fps": FPS,
        "units": UNITS[representation],
        "frame": FRAMES[pose_frame(state)],
        "pose_frame": pose_frame(state),
        "preset": state.get("preset", "custom"),
        "config": config.to_dict(),
        "dataset": state["dataset"],
        "training": training_record(state),
        "validation": validation,
        f"parity_max_abs_{UNITS[representation]}": parity,
    }


FRAMES = {"model": "root-relative, global translation and root rotation removed",
          "upright": "upright: each frame's root translation and heading removed, the body's tilt kept (world-frame "
                     "requests)"}


def pose_frame(state: dict) -> str:
    """The frame a run's positions were in (mgcn-train --frame): "model" or "upright"."""
    return str(state.get("args", {}).get("frame", "model"))


def validation_sequences(spec: DatasetSpec, root: Path | None,
                         representation: Representation = "positions") -> list[Sequence] | None:
    """The validation split, read once for both the card's accuracy and the parity check; None without data."""
    try:
        return load_split(spec, "val", root or default_data_root(), representation=representation)
    except FileNotFoundError:
        return None


def validation_summary(network: Network, spec: DatasetSpec, sequences: list[Sequence]) -> dict:
    """Averages on the validation split under the dataset's test protocols and its selection protocol,
    model and zero velocity: full tree and used joints (positions), Euler MAE and FK MPJPE (angles)."""
    protocols = tuple(dict.fromkeys((*spec.test_protocols, spec.validation_protocol)))
    results = evaluate(torch_predictor(network, torch.device("cpu")), spec, sequences, network.config.horizon,
                       protocols, representation=network.config.representation)
    headline = "full" if network.config.representation == "positions" else "mae"  # the tables' metric
    folder = ",".join(spec.splits["val"]) + (" (held-out files)" if "val" in spec.holdout_from.values() else "")
    return {"folder": folder, **{p: t["average"] for p, t in results.items()},
            "per_action": {p: {a: e["model"][headline] for a, e in t.items() if "model" in e and a != "average"}
                           for p, t in results.items()}}


def _member(checkpoint: Path, state: dict) -> dict:
    """What a card says of one ensemble member: where it came from, its network and its training."""
    return {"checkpoint": str(checkpoint), "config": state["config"], **training_record(state),
            "weights": weights_record(checkpoint)}


def export_checkpoint(checkpoint: Path, out_dir: Path, name: str | None = None, data_root: Path | None = None,
                      preset: str | None = None, mirror_average: bool = False,
                      members: list[Path] | tuple[Path, ...] = (), first: Path | None = None) -> Path:
    """`members`: further checkpoints whose mean forecast with `checkpoint`'s is exported (an ensemble);
    `first`: a shorter-horizon checkpoint whose frames open `checkpoint`'s forecast (a joined forecast)."""
    network, state = load_checkpoint(checkpoint)
    joined = None
    if first is not None:
        if members or mirror_average:
            raise ValueError("a joined forecast is of two plain networks: no ensemble members, no mirror average")
        short, short_state = load_checkpoint(first)
        if short_state["dataset"] != state["dataset"]:
            raise ValueError(f"{first} was trained on {short_state['dataset']}, {checkpoint} on {state['dataset']}")
        if pose_frame(short_state) != pose_frame(state):
            raise ValueError(f"{first} was trained in the {pose_frame(short_state)} frame, {checkpoint} in the "
                             f"{pose_frame(state)} frame")
        network = JoinedForecast(short, network)
        joined = {"first_frames": _member(first, short_state), "blend_frames": BLEND_FRAMES}
    ensemble, loaded = [], [load_checkpoint(path) for path in members]
    if members:
        for path, (_, other) in zip(members, loaded):
            if other["dataset"] != state["dataset"]:
                raise ValueError(f"{path} was trained on {other['dataset']}, {checkpoint} on {state['dataset']}")
        network = EnsembleAveraged([network, *(member for member, _ in loaded)])
        ensemble = [_member(checkpoint, state), *(_member(p, s) for p, (_, s) in zip(members, loaded))]
    representation = network.config.representation
    if mirror_average:  # the graph, its validation, parity and calibration are all of the averaged forecast
        network = MirrorAveraged(network)
    state["preset"] = preset or state.get("preset") or state.get("args", {}).get("preset", "custom")
    name = name or f"{state['dataset']}-{state['preset']}-t{network.config.horizon}"
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.onnx"
    spec = get_dataset(state["dataset"])
    data = "upright" if pose_frame(state) == "upright" else representation
    sequences = validation_sequences(spec, data_root, data)
    validation = None if sequences is None else validation_summary(network, spec, sequences)
    if validation is not None:  # an all-subject fit's validation scores are in-sample: the card says so
        states = [state, *([short_state] if first is not None else []), *(other for _, other in loaded)]
        trained = {folder for s in states for folder in training_data(s)["folders"]}
        validation["held_out"] = validation_held_out(spec, trained)
    draft = path.with_name(f".{path.name}.draft")  # the model folder only ever holds finished, carded models
    export_onnx(network, draft)
    parity = parity_error(network, draft, _parity_windows(spec, sequences, representation))
    if parity > PARITY_LIMIT[representation]:
        draft.unlink()
        raise RuntimeError(f"onnxruntime differs from PyTorch by {parity:.6f} {UNITS[representation]} "
                           f"(> {PARITY_LIMIT[representation]})")
    card = make_card(name, network, state, validation, parity) | {"mirror_average": mirror_average,
                                                                   "passes": forward_passes(network)}
    card["training"]["weights"] = weights_record(checkpoint)
    if ensemble:
        card["ensemble"] = ensemble
    if joined:
        card["joined"] = joined
    if sequences is not None and representation == "positions":  # radii for "uncertainty": split conformal
        predict, horizon = torch_predictor(network, torch.device("cpu")), network.config.horizon
        card["calibration"] = calibrate_predictor(predict, spec, sequences, horizon)
        world = load_split(spec, "val", data_root or default_data_root(), representation="world")
        card["calibration"]["world"] = calibrate_world([(predict, world)], card, horizon)
    if sequences is not None:
        note_untrained_actions(card, data_root)
    if representation == "positions" and spec.skeleton.keypoint_layouts:
        try:
            card["skeleton"]["keypoint_layouts"] = fit_layouts(spec.skeleton, training_sequences(card, data_root))
        except FileNotFoundError:
            pass  # no training data here: the model serves its own joints and its full tree
    attach_card(draft, card)
    draft.replace(path)
    draft.with_suffix(".json").replace(path.with_suffix(".json"))
    return path


def _parity_windows(spec: DatasetSpec, sequences: list[Sequence] | None,
                    representation: Representation) -> np.ndarray:
    """Real validation windows where the data is present, else synthetic moving poses (or angles)."""
    if sequences is not None:
        windows = np.stack([s.frames[i:i + INPUT_FRAMES] for s in sequences[:8] for i in (0, len(s.frames) // 2)])
        return scorer(spec, representation).observe(windows, INPUT_FRAMES)
    nodes = node_layout(spec.skeleton, representation).nodes
    scale, step = (300.0, 5.0) if representation == "positions" else (0.5, 0.02)
    rng = np.random.default_rng(0)
    base = rng.normal(scale=scale, size=(16, 1, nodes))
    return base + rng.normal(scale=step, size=(16, 1, nodes)) * np.arange(INPUT_FRAMES)[None, :, None]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="mgcn-export",
        description="Export a checkpoint to ONNX (opset 17, dynamic batch, DCT/padding/IDCT inside) with its "
                    "model card in metadata_props and beside it as JSON; checks parity with PyTorch.")
    parser.add_argument("checkpoint", type=Path, help="best.pt from mgcn-train")
    parser.add_argument("--out", type=Path, default=Path("service/models"), help="models folder")
    parser.add_argument("--name", help="model name (default: <dataset>-<preset>-t<horizon>)")
    parser.add_argument("--preset", help="preset name to record in the card (default: from the run's arguments)")
    parser.add_argument("--data-root", type=Path, default=None)
    parser.add_argument("--mirror-average", action="store_true",
                        help="position models: average the forecast with the mirrored forecast of the mirrored poses")
    parser.add_argument("--with", dest="members", type=Path, action="append", default=[], metavar="CHECKPOINT",
                        help="export the mean forecast of the checkpoint and this one (repeatable: an ensemble; "
                             "same dataset, skeleton, representation, frames and horizon)")
    parser.add_argument("--first", type=Path, metavar="CHECKPOINT",
                        help="open the forecast with this shorter-horizon checkpoint's frames, the offset at its "
                             f"last frame fading over {BLEND_FRAMES} more (a joined forecast, two passes)")
    args = parser.parse_args(argv)
    try:
        path = export_checkpoint(args.checkpoint, args.out, args.name, args.data_root, args.preset,
                                 args.mirror_average, args.members, args.first)
    except ValueError as error:
        parser.error(str(error))
    card = json.loads(path.with_suffix(".json").read_text())
    units = card["units"]
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB), parity {card[f'parity_max_abs_{units}']:.6f} {units}")


if __name__ == "__main__":
    main()
