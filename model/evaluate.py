"""mgcn-eval: MPJPE tables of a checkpoint or an exported ONNX model, next to zero velocity."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from model.cards import trained_folders
from model.cli import require_training_extras
from model.data import default_data_root, get_dataset, load_sequences, load_split
from model.evaluation import Predictor, evaluate, zero_velocity
from model.skeleton import Skeleton
from model.windows import INPUT_FRAMES, PROTOCOLS
from service.core.onnx_options import session_options


def metric_labels(skeleton: Skeleton) -> dict[str, str]:
    """What each table reports: MPJPE over the full tree and the used joints (32 and 22 for H3.6M, 38 and 25
    for CMU), mm; or the Euler-angle MAE, rad."""
    return {"full": f"{skeleton.num_joints}-joint (papers' convention), mm",
            "used": f"{skeleton.num_used} used joints, mm", "mae": "Euler-angle MAE (Martinez et al. 2017), rad",
            "mae_wrapped": "Euler-angle MAE with each difference wrapped to [-pi, pi) (not the literature's), rad",
            "fk": f"{skeleton.num_joints}-joint MPJPE of the angles through forward kinematics, mm"}


def load_predictor(path: Path, threads: int | None = None) -> tuple[Predictor, dict]:
    """A checkpoint (.pt) or ONNX model -> (predict, description with horizon, dataset and the folders it trained
    on, None where a card does not say); `threads` bounds an ONNX model's threads (default: onnxruntime's, every
    core)."""
    if path.suffix == ".onnx":
        import onnxruntime

        options = onnxruntime.SessionOptions() if threads is None else session_options(threads, allow_spinning=False)
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        meta = session.get_modelmeta().custom_metadata_map
        card = json.loads(meta["card"])

        def predict(observed: np.ndarray) -> np.ndarray:
            return np.concatenate([session.run(None, {"poses": observed[i:i + 256].astype(np.float32)})[0]
                                   for i in range(0, len(observed), 256)])
        return predict, {"horizon": card["horizon"], "dataset": card["dataset"], "model": card["name"],
                         "representation": card.get("representation", "positions"),
                         "trained_on": trained_folders(card)}

    require_training_extras(f"mgcn-eval on a checkpoint ({path.name}; an exported .onnx needs no torch)")
    import torch

    from model.checkpoint import load_checkpoint, torch_predictor
    from model.export import training_data

    network, state = load_checkpoint(path)
    return torch_predictor(network, torch.device("cpu")), {
        "horizon": network.config.horizon, "dataset": state["dataset"], "model": str(path),
        "representation": network.config.representation, "trained_on": training_data(state)["folders"]}


def ensemble_predictor(paths: list[Path], horizon: int | None = None,
                       threads: int | None = None) -> tuple[Predictor, int]:
    """The mean forecast of several models (.onnx or .pt) over `horizon` frames (default: the longest
    model's), and that horizon. Each future frame is the mean of the models that forecast it, so a 10-frame
    model joins a 25-frame one over the first 10 frames only (where it is the better of the two); a horizon
    that no model reaches is an error."""
    loaded = [load_predictor(p, threads) for p in paths]
    longest = max(about["horizon"] for _, about in loaded)
    horizon = horizon or longest
    if longest < horizon:
        raise ValueError(f"{paths} forecast {longest} frames at the most, fewer than {horizon}")

    def predict(observed: np.ndarray) -> np.ndarray:
        forecasts = [one(observed)[:, :horizon] for one, _ in loaded]
        total = np.zeros_like(max(forecasts, key=lambda f: f.shape[1]))
        covering = np.zeros(horizon)
        for forecast in forecasts:
            total[:, :forecast.shape[1]] += forecast
            covering[:forecast.shape[1]] += 1
        return total / covering[None, :, None]
    return predict, horizon


def load_peer(path: Path, units: str = "m", history: int | None = None) -> tuple[Predictor, dict]:
    """Another project's ONNX model (e.g. siMLPe): input (batch, observed, J*3), output (batch, horizon, J*3).

    Its observed frames and horizon are read from the graph's shapes; `units` is what it computes in.
    `history` < its observed frames shows it only that many real frames, the earlier ones holding the first
    of them still: what the peer makes of only the 10 frames our models see.
    """
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (inputs,), (outputs,) = session.get_inputs(), session.get_outputs()
    observed_frames, horizon = inputs.shape[1], outputs.shape[1]
    if not (isinstance(observed_frames, int) and isinstance(horizon, int)):
        raise ValueError(f"{path}: frames must be fixed in the graph, got {inputs.shape} -> {outputs.shape}")
    history = observed_frames if history is None else history
    if not 1 <= history <= observed_frames:
        raise ValueError(f"{path.name} observes {observed_frames} frames; a history of {history} is not 1 to that")
    scale = {"m": 1000.0, "mm": 1.0}[units]
    held = observed_frames - history  # frames before the history, each the history's first pose

    def predict(observed: np.ndarray) -> np.ndarray:
        shown = np.concatenate([np.repeat(observed[:, held:held + 1], held, axis=1), observed[:, held:]], axis=1)
        chunks = [session.run(None, {inputs.name: (shown[i:i + 256] / scale).astype(np.float32)})[0]
                  for i in range(0, len(shown), 256)]
        return np.concatenate(chunks) * scale
    name = path.name + (f" (last {history} frames real)" if held else "")
    return predict, {"horizon": horizon, "observed_frames": observed_frames, "model": name}


def first_frames(predict: Predictor, frames: int) -> Predictor:
    """A longer-horizon predictor cut to its first `frames` frames: one model serving both horizons."""
    return lambda observed: predict(observed)[:, :frames]


def markdown(results: dict, title: str, skeleton: Skeleton) -> str:
    """One table per protocol and metric: the model with zero velocity in brackets."""
    lines = []
    for protocol, table in results.items():
        first = next(e for e in table.values() if not e.get("missing"))
        for joint_set in first["model"]:
            label = metric_labels(skeleton)[joint_set]
            columns = first["model"][joint_set].keys()
            lines += [f"\n**{title}: `{protocol}` windows, {label} (zero velocity in brackets)**\n",
                      "| action | " + " | ".join(f"{ms} ms" for ms in columns) + " |",
                      "|---|" + "---|" * len(columns)]
            for action, entry in table.items():
                if entry.get("missing"):
                    lines.append(f"| {action} | " + " | ".join("no file here" for _ in columns) + " |")
                    continue
                digits = 3 if joint_set.startswith("mae") else 1
                model, still = entry["model"][joint_set], entry["zero_velocity"][joint_set]
                cells = [f"{model[ms]:.{digits}f} ({still[ms]:.{digits}f})" for ms in columns]
                name = f"**{action}**" if action == "average" else action
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(predict: Predictor, spec, sequences, horizon: int, path: Path, count: int = 3) -> None:
    """Side views of observed (grey), predicted (red) and true (blue) skeletons for a few test windows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from model.windows import INPUT_FRAMES, protocol_windows

    skeleton = spec.skeleton
    used = list(skeleton.used_joints)
    parents = skeleton.used_parents()
    protocol = spec.test_protocols[0]
    actions = [a for a in spec.actions if len(protocol_windows(sequences, a, protocol, INPUT_FRAMES + horizon))][:count]
    fig, axes = plt.subplots(len(actions), 1, figsize=(12, 2.6 * len(actions)), squeeze=False)
    for ax, action in zip(axes[:, 0], actions):
        window = protocol_windows(sequences, action, protocol, INPUT_FRAMES + horizon)[0][:, used]
        predicted = predict(window[None, :INPUT_FRAMES].reshape(1, INPUT_FRAMES, -1))[0].reshape(horizon, -1, 3)
        shown = [*range(0, INPUT_FRAMES, 3), *range(INPUT_FRAMES, INPUT_FRAMES + horizon, max(1, horizon // 5))]
        for k, frame in enumerate(shown):
            shift = k * 700.0
            poses = [(window[frame], "0.5")] if frame < INPUT_FRAMES else [
                (window[frame], "tab:blue"), (predicted[frame - INPUT_FRAMES], "tab:red")]
            for pose, colour in poses:
                for j, p in enumerate(parents):  # joints without a predicted parent hang from the root (origin)
                    end = pose[p] if p >= 0 else np.zeros(3)
                    ax.plot([pose[j, 0] + shift, end[0] + shift], [pose[j, 1], end[1]], color=colour, lw=1.5)
        ax.set_title(f"{action}: observed (grey), predicted (red), true (blue)", fontsize=9)
        ax.set_aspect("equal")
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="mgcn-eval",
        description="MPJPE (mm) per action at 80..1000 ms under the srnn8 / 256 (Human3.6M), cmu (official CMU) "
                    "or all test windows, for a "
                    "checkpoint or ONNX model on a subject or test folder; without a model, zero velocity only.")
    parser.add_argument("model", nargs="?", type=Path, help="checkpoint .pt or exported .onnx")
    parser.add_argument("--peer", type=Path, metavar="ONNX",
                        help="score another project's ONNX model instead (e.g. ../shared/peers/simlpe/"
                             "simlpe_rollout25.onnx): windows start earlier by its extra observed frames, "
                             "so the scored future frames are the same as for our models")
    parser.add_argument("--peer-units", choices=["m", "mm"], default="m", help="what the peer computes in")
    parser.add_argument("--peer-history", type=int, metavar="FRAMES",
                        help="show the peer only its last FRAMES observed frames (10: what our models see), "
                             "the earlier ones holding the first of them still; default: all it observes")
    parser.add_argument("--dataset", choices=["h36m", "cmu"], help="default: the model's")
    parser.add_argument("--folder", help="subject or split folder (e.g. S11, S5, test) or a path; "
                                         "default: the dataset's validation split")
    parser.add_argument("--horizon", type=int, choices=[10, 25],
                        help="frames to score: for zero velocity, or a 25-frame model's first 10")
    parser.add_argument("--protocols", nargs="+", choices=PROTOCOLS,
                        help="default: the dataset's (h36m: srnn8 256; cmu: cmu, the official CMU rule)")
    parser.add_argument("--representation", choices=["positions", "expmap"], default="positions",
                        help="for zero velocity: 'expmap' scores joint angles by Euler MAE (rad), as Table I "
                             "(a model's own representation comes from its checkpoint)")
    parser.add_argument("--data-root", type=Path, default=None)
    parser.add_argument("--json", type=Path, help="write the full results here")
    parser.add_argument("--figure", type=Path, help="write a PNG of a few predicted windows here")
    args = parser.parse_args(argv)

    if args.peer is not None:
        if args.model is not None or args.figure:
            parser.error("--peer takes no model and no --figure")
        try:
            predict, about = load_peer(args.peer, args.peer_units, args.peer_history)
        except ValueError as error:
            parser.error(str(error))
        horizon, dataset = about["horizon"], args.dataset or "h36m"
        if args.horizon not in (None, horizon):
            parser.error(f"the peer predicts {horizon} frames; --horizon {args.horizon} does not apply")
    elif args.peer_history is not None:
        parser.error("--peer-history applies to --peer")
    elif args.model is not None:
        predict, about = load_predictor(args.model)
        horizon, dataset = about["horizon"], args.dataset or about["dataset"]
        if args.horizon is not None and args.horizon > horizon:
            parser.error(f"the model predicts {horizon} frames; --horizon {args.horizon} is beyond it")
        if args.horizon is not None and args.horizon < horizon:  # score a longer model's first frames
            horizon, predict = args.horizon, first_frames(predict, args.horizon)
            about["model"] += f" (first {horizon} frames)"
    else:
        if args.dataset is None or args.horizon is None:
            parser.error("without a model, give --dataset and --horizon for the zero-velocity baseline")
        dataset, horizon, about = args.dataset, args.horizon, {"model": "zero velocity"}
        predict = None
    representation = about.get("representation", args.representation)  # a checkpoint says what it predicts
    if args.figure and representation != "positions":
        parser.error("--figure draws position models")
    spec = get_dataset(dataset)
    root = args.data_root or default_data_root()
    sequences = (load_sequences(spec, [args.folder], root, representation=representation) if args.folder
                 else load_split(spec, "val", root, representation=representation))
    if not sequences:
        sys.exit(f"no {dataset} files found in {args.folder or 'the validation split'} under {root}")
    results = evaluate(predict or (lambda observed: zero_velocity(observed, horizon)), spec, sequences, horizon,
                       tuple(args.protocols or spec.test_protocols), about.get("observed_frames", INPUT_FRAMES),
                       representation)
    print(markdown(results, f"{about['model']} on {dataset} {args.folder or 'val'}, horizon {horizon}", spec.skeleton))
    if args.json:
        args.json.write_text(json.dumps({"about": about, "folder": args.folder, "results": results}, indent=1))
    if args.figure and predict is not None:
        figure(predict, spec, sequences, horizon, args.figure)


if __name__ == "__main__":
    main()
