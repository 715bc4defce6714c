"""mgcn-eval: MPJPE tables of a checkpoint or an exported ONNX model, next to zero velocity."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from model.data import default_data_root, get_dataset, load_sequences, load_split
from model.evaluation import Predictor, evaluate, zero_velocity
from model.windows import PROTOCOLS

JOINT_SETS = {"full": "32-joint (papers' convention)", "used": "used joints"}


def load_predictor(path: Path) -> tuple[Predictor, dict]:
    """A checkpoint (.pt) or ONNX model -> (predict, description with horizon and dataset)."""
    if path.suffix == ".onnx":
        import onnxruntime

        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        meta = session.get_modelmeta().custom_metadata_map
        card = json.loads(meta["card"])

        def predict(observed: np.ndarray) -> np.ndarray:
            return np.concatenate([session.run(None, {"poses": observed[i:i + 256].astype(np.float32)})[0]
                                   for i in range(0, len(observed), 256)])
        return predict, {"horizon": card["horizon"], "dataset": card["dataset"], "model": card["name"]}

    import torch

    from model.mgcn import MGCN
    from model.presets import make_config
    from model.train import torch_predictor

    state = torch.load(path, map_location="cpu", weights_only=False)
    network = MGCN(make_config("paper", **state["config"]))
    network.load_state_dict(state["model"])
    return torch_predictor(network, torch.device("cpu")), {
        "horizon": network.config.horizon, "dataset": state["dataset"], "model": str(path)}


def markdown(results: dict, title: str) -> str:
    """One table per protocol and joint set: model MPJPE with zero velocity in brackets, mm."""
    lines = []
    for protocol, table in results.items():
        for joint_set, label in JOINT_SETS.items():
            columns = next(e for e in table.values() if not e.get("missing"))["model"][joint_set].keys()
            lines += [f"\n**{title}: `{protocol}` windows, {label}, mm (zero velocity in brackets)**\n",
                      "| action | " + " | ".join(f"{ms} ms" for ms in columns) + " |",
                      "|---|" + "---|" * len(columns)]
            for action, entry in table.items():
                if entry.get("missing"):
                    lines.append(f"| {action} | " + " | ".join("missing" for _ in columns) + " |")
                    continue
                cells = [f"{entry['model'][joint_set][ms]:.1f} ({entry['zero_velocity'][joint_set][ms]:.1f})"
                         for ms in columns]
                name = f"**{action}**" if action == "average" else action
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(predict: Predictor, spec, sequences, horizon: int, path: Path, count: int = 3) -> None:
    """Side views of observed (grey), predicted (red) and true (blue) skeletons for a few srnn8 windows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from model.windows import INPUT_FRAMES, protocol_windows

    skeleton = spec.skeleton
    used = list(skeleton.used_joints)
    parents = skeleton.used_parents()
    actions = [a for a in spec.actions if len(protocol_windows(sequences, a, "srnn8", INPUT_FRAMES + horizon))][:count]
    fig, axes = plt.subplots(len(actions), 1, figsize=(12, 2.6 * len(actions)), squeeze=False)
    for ax, action in zip(axes[:, 0], actions):
        window = protocol_windows(sequences, action, "srnn8", INPUT_FRAMES + horizon)[0][:, used]
        predicted = predict(window[None, :INPUT_FRAMES].reshape(1, INPUT_FRAMES, -1))[0].reshape(horizon, -1, 3)
        shown = list(range(0, INPUT_FRAMES, 3)) + list(range(INPUT_FRAMES, INPUT_FRAMES + horizon, max(1, horizon // 5)))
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
        description="MPJPE (mm) per action at 80..1000 ms under the srnn8 / 256 / all test windows, for a "
                    "checkpoint or ONNX model on a subject or test folder; without a model, zero velocity only.")
    parser.add_argument("model", nargs="?", type=Path, help="checkpoint .pt or exported .onnx")
    parser.add_argument("--dataset", choices=["h36m", "cmu"], help="default: the model's")
    parser.add_argument("--folder", help="subject or split folder (e.g. S11, S5, test) or a path; "
                                         "default: the dataset's validation split")
    parser.add_argument("--horizon", type=int, choices=[10, 25], help="baseline-only runs: frames to score")
    parser.add_argument("--protocols", nargs="+", choices=PROTOCOLS, default=["srnn8", "256"])
    parser.add_argument("--data-root", type=Path, default=None)
    parser.add_argument("--json", type=Path, help="write the full results here")
    parser.add_argument("--figure", type=Path, help="write a PNG of a few predicted windows here")
    args = parser.parse_args(argv)

    if args.model is not None:
        predict, about = load_predictor(args.model)
        horizon, dataset = about["horizon"], args.dataset or about["dataset"]
        if args.horizon not in (None, horizon):
            parser.error(f"the model predicts {horizon} frames; --horizon {args.horizon} does not apply")
    else:
        if args.dataset is None or args.horizon is None:
            parser.error("without a model, give --dataset and --horizon for the zero-velocity baseline")
        dataset, horizon, about = args.dataset, args.horizon, {"model": "zero velocity"}
        predict = None
    spec = get_dataset(dataset)
    root = args.data_root or default_data_root()
    sequences = load_sequences(spec, [args.folder], root) if args.folder else load_split(spec, "val", root)
    if not sequences:
        sys.exit(f"no {dataset} files found in {args.folder or 'the validation split'} under {root}")
    results = evaluate(predict or (lambda observed: zero_velocity(observed, horizon)), spec, sequences, horizon,
                       tuple(args.protocols))
    print(markdown(results, f"{about['model']} on {dataset} {args.folder or 'val'}, horizon {horizon}"))
    if args.json:
        args.json.write_text(json.dumps({"about": about, "folder": args.folder, "results": results}, indent=1))
    if args.figure and predict is not None:
        figure(predict, spec, sequences, horizon, args.figure)


if __name__ == "__main__":
    main()
