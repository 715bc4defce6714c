"""Keypoint layouts of a position model: poses from tools that give a subset of the tree (the 17 H3.6M keypoints
of 3D pose estimators) lack some of the model's joints (toes, hands). A linear map from the joints they have,
fitted on the subjects the model trained on, fills those in; the card carries it and the service applies it.
The filled-in joints are tens of millimetres off, but the network's forecast of the keypoints barely depends on
them (docs/accuracy.md has the measured difference).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from model.cards import attach_card, trained_folders
from model.data import Sequence, default_data_root, get_dataset, load_sequences
from model.skeleton import Skeleton

FIT_STRIDE = 4  # every 4th 25 fps frame: plenty of poses for a linear map, a quarter of the work
RIDGE = 1e-3  # keeps the normal equations well posed; negligible against coordinates in mm


def fit_layout(skeleton: Skeleton, joints: tuple[int, ...], sequences: list[Sequence]) -> dict:
    """A card's block for one keypoint layout: its joints, the model joints it lacks, and the least-squares map
    (present coordinates, 1) -> lacking coordinates over the sequences' model-frame poses."""
    used = list(skeleton.used_joints)
    present = [i for i, j in enumerate(used) if j in joints]
    lacking = [i for i, j in enumerate(used) if j not in joints]
    poses = np.concatenate([s.frames[::FIT_STRIDE][:, used] for s in sequences]).astype(np.float64)
    design = np.concatenate([poses[:, present].reshape(len(poses), -1), np.ones((len(poses), 1))], axis=1)
    target = poses[:, lacking].reshape(len(poses), -1)
    weights = np.linalg.solve(design.T @ design + RIDGE * np.eye(design.shape[1]), design.T @ target)
    error = np.linalg.norm((design @ weights - target).reshape(len(poses), len(lacking), 3), axis=-1).mean(0)
    return {"joints": list(joints), "imputed": [used[i] for i in lacking], "weights": weights.round(7).tolist(),
            "fitted_on": {"folders": sorted({s.folder for s in sequences}), "poses": len(poses),
                          "imputed_error_mm": error.round(1).tolist()}}


def fit_layouts(skeleton: Skeleton, sequences: list[Sequence]) -> dict:
    """Every keypoint layout of the skeleton, fitted on the sequences ({} where it has none)."""
    return {name: fit_layout(skeleton, joints, sequences) for name, joints in skeleton.keypoint_layouts.items()}


def training_sequences(card: dict, root: Path | None = None) -> list[Sequence]:
    """The recordings, in the model's frame (upright for an upright model), of the folders a card says it trained
    on (the dataset's training split where it does not say)."""
    spec = get_dataset(card["dataset"])
    folders = trained_folders(card) or list(spec.splits["train"])
    frame = "upright" if card.get("pose_frame") == "upright" else "positions"
    return load_sequences(spec, folders, root or default_data_root(), representation=frame)


def main(argv: list[str] | None = None) -> None:

    parser = argparse.ArgumentParser(prog="mgcn-keypoints", description="Fit a position model's keypoint layouts "
                                     "(h36m17) on the subjects it trained on and write them into its card.")
    parser.add_argument("model", type=Path, help="an exported .onnx (its card is rewritten in place)")
    parser.add_argument("--data-root", type=Path, default=None)
    args = parser.parse_args(argv)
    card = json.loads(args.model.with_suffix(".json").read_text())
    if card.get("representation", "positions") != "positions":
        raise SystemExit(f"{args.model}: keypoint layouts are for position models")
    skeleton = get_dataset(card["dataset"]).skeleton
    if not skeleton.keypoint_layouts:
        raise SystemExit(f"{args.model}: the {skeleton.name} skeleton has no keypoint layouts")
    card["skeleton"]["keypoint_layouts"] = fit_layouts(skeleton, training_sequences(card, args.data_root))
    attach_card(args.model, card)
    for name, block in card["skeleton"]["keypoint_layouts"].items():
        fitted = block["fitted_on"]
        print(f"{args.model.name}: {name} from {' '.join(fitted['folders'])} ({fitted['poses']} poses); imputed "
              f"joints {block['imputed']} off by {fitted['imputed_error_mm']} mm there")


if __name__ == "__main__":
    main()
