"""mgcn-root-path: the root's own path for world-frame answers, where a person will be and which way they face.

The pose networks forecast a body with each frame's root translation and heading removed; a world-frame answer
puts them back. Continued at constant velocity they are wrong at every start, stop and turn. This small network
predicts them from what the service already has for a world-frame window: its model-frame joints and the root's
observed path, relative to the last observed frame (`service.core.frames.relative_path`). It predicts the
change from constant velocity, so an untrained one is constant velocity; its loss is the world-frame error the
path gives the true future body, so a heading error weighs what it moves the joints. One network per dataset
serves every pose model of that skeleton, at every horizon up to its own.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.data import default_data_root, get_dataset, load_sequences, load_split
from model.skeleton import get_skeleton
from model.windows import INPUT_FRAMES, protocol_windows
from service.core.card import ModelCard
from service.core.frames import PoseFormat, constant_velocity_path, relative_path, to_model_frame
from service.core.root_path import CARD_FORMAT
from service.settings import BUNDLED_MODELS

HORIZON = 25  # one second: a 10-frame answer takes the first 10 frames
HIDDEN = 512
TEST_MS = (80, 160, 320, 400, 560, 1000)


class RootPathNet(nn.Module):
    """(n, 10, joints*3) model-frame mm and (n, 10, 4) relative observed path -> (n, horizon, 4) relative
    future path: constant velocity plus a learned change (mm and rad)."""

    def __init__(self, nodes: int, horizon: int = HORIZON, hidden: int = HIDDEN) -> None:
        super().__init__()
        self.nodes, self.horizon = nodes, horizon
        self.layers = nn.Sequential(nn.Linear(INPUT_FRAMES * (nodes + 4), hidden), nn.GELU(),
                                    nn.Linear(hidden, hidden), nn.GELU(), nn.Linear(hidden, horizon * 4))
        nn.init.zeros_(self.layers[-1].weight)
        nn.init.zeros_(self.layers[-1].bias)
        self.register_buffer("scale", torch.tensor([1000.0, 1000.0, 1000.0, 1.0]), persistent=False)
        self.register_buffer("steps", torch.arange(1, horizon + 1, dtype=torch.float32)[:, None], persistent=False)

    def forward(self, poses: torch.Tensor, path: torch.Tensor) -> torch.Tensor:
        step = path[:, -1] - path[:, -2]  # relative to the last frame, whose own entry is 0
        step = torch.cat([step[:, :3], torch.remainder(step[:, 3:] + math.pi, 2 * math.pi) - math.pi], dim=1)
        features = torch.cat([poses.flatten(1) / 1000.0, (path / self.scale).flatten(1)], dim=1)
        change = self.layers(features).unflatten(1, (self.horizon, 4)) * self.scale
        return path[:, -1:] + self.steps * step[:, None] + change


def _rot_y(heading: torch.Tensor) -> torch.Tensor:
    """service.core.frames' rotation about the vertical axis, for a batch of (n, frames) angles."""
    c, s = torch.cos(heading), torch.sin(heading)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([c, zero, s, zero, one, zero, -s, zero, c], dim=-1).unflatten(-1, (3, 3))


def placed_body(body: torch.Tensor, path: torch.Tensor) -> torch.Tensor:
    """(n, T, joints, 3) model-frame bodies placed on (n, T, 4) relative root paths (the root itself a joint at
    0): the world-frame joints relative to the last observed frame."""
    with_root = torch.cat([torch.zeros_like(body[:, :, :1]), body], dim=2)
    return torch.einsum("ntjc,ntdc->ntjd", with_root, _rot_y(path[..., 3])) + path[..., None, :3]


def path_error(predicted: torch.Tensor, truth: torch.Tensor, body: torch.Tensor) -> torch.Tensor:
    """(n, T) mean joint distance between the true future body on the predicted and on the true path, mm."""
    return (placed_body(body, predicted) - placed_body(body, truth)).norm(dim=-1).mean(dim=-1)


def model_frame(sequence_frames: np.ndarray, card: ModelCard) -> tuple[np.ndarray, np.ndarray]:
    """A world-frame recording (frames, full tree, 3) -> the service's model-frame rows and root motion."""
    rows, motion = to_model_frame(sequence_frames, PoseFormat(layout="h36m32" if card.skeleton == "h36m"
                                                               else "cmu38", frame="world"), card)
    assert motion is not None
    return rows, motion


class Windows:
    """Every training window of 10 + HORIZON frames as a start row into all recordings' rows and motions."""

    def __init__(self, recordings: list[tuple[np.ndarray, np.ndarray]], stride: int) -> None:
        length = INPUT_FRAMES + HORIZON
        self.rows = np.concatenate([r for r, _ in recordings])
        self.motion = np.concatenate([m for _, m in recordings])
        offsets = np.cumsum([0] + [len(r) for r, _ in recordings[:-1]])
        self.starts = np.concatenate([o + np.arange(0, len(r) - length + 1, stride)
                                      for o, (r, _) in zip(offsets, recordings)])

    def batch(self, starts: np.ndarray, mirror: np.ndarray | None = None, swap: list[int] | None = None
              ) -> tuple[torch.Tensor, ...]:
        """(observed rows, observed relative path, future relative path, future bodies) of these windows;
        `mirror` (n,) booleans mirror those windows (x negated, sides swapped, heading negated)."""
        frames = starts[:, None] + np.arange(INPUT_FRAMES + HORIZON)
        rows = self.rows[frames].reshape(len(starts), INPUT_FRAMES + HORIZON, -1, 3)
        motion = self.motion[frames].copy()
        if mirror is not None and mirror.any():
            rows[mirror] = rows[mirror][:, :, swap] * np.array([-1.0, 1.0, 1.0], np.float32)
            motion[mirror, :, 0] *= -1
            motion[mirror, :, 3] *= -1
        path = relative_path(motion, INPUT_FRAMES - 1).astype(np.float32)
        return (torch.from_numpy(rows[:, :INPUT_FRAMES].reshape(len(starts), INPUT_FRAMES, -1)),
                torch.from_numpy(path[:, :INPUT_FRAMES]), torch.from_numpy(path[:, INPUT_FRAMES:]),
                torch.from_numpy(rows[:, INPUT_FRAMES:]))


def scores(network: RootPathNet, windows: np.ndarray, card: ModelCard) -> dict[str, dict[str, float]]:
    """Test windows (n, 10 + HORIZON, full tree, 3) of world positions -> the root-path error (mm, the true
    body placed on the path) at TEST_MS, constant velocity against the network."""
    recordings = [model_frame(w, card) for w in windows]
    rows = np.stack([r for r, _ in recordings]).reshape(len(windows), INPUT_FRAMES + HORIZON, -1, 3)
    motion = np.stack([m for _, m in recordings])
    truth = torch.from_numpy(relative_path(motion, INPUT_FRAMES - 1).astype(np.float32))
    observed, future = truth[:, :INPUT_FRAMES], truth[:, INPUT_FRAMES:]
    body = torch.from_numpy(rows[:, INPUT_FRAMES:])
    constant = torch.from_numpy(relative_path(np.concatenate([motion[:, :INPUT_FRAMES], constant_velocity_path(
        motion[:, :INPUT_FRAMES], HORIZON)], axis=1), INPUT_FRAMES - 1)[:, INPUT_FRAMES:].astype(np.float32))
    with torch.no_grad():
        predicted = network(torch.from_numpy(rows[:, :INPUT_FRAMES].reshape(len(windows), INPUT_FRAMES, -1)),
                            observed)
    frames = {str(ms): round(ms * 25 / 1000) - 1 for ms in TEST_MS}
    return {name: {ms: round(float(path_error(p, future, body)[:, f].mean()), 2) for ms, f in frames.items()}
            for name, p in (("constant_velocity", constant), ("root_path", predicted))}


def validation(network: RootPathNet, spec, card: ModelCard, sequences: list) -> dict:
    """Per protocol, the root-path error averaged over actions, on world recordings the network did not train on."""
    result: dict = {"folder": ",".join(sorted({s.folder for s in sequences}))}
    for protocol in spec.test_protocols:
        per_action = [scores(network, w, card) for action in spec.actions
                      if len(w := protocol_windows(sequences, action, protocol, INPUT_FRAMES + HORIZON))]
        result[protocol] = {name: {ms: round(float(np.mean([a[name][ms] for a in per_action])), 2)
                                   for ms in per_action[0][name]} for name in per_action[0]}
    return result


def recordings(sequences: list) -> set[tuple[str, str, int]]:
    return {(s.folder, s.action, s.subaction) for s in sequences}


def export(network: RootPathNet, path: Path, card: dict) -> None:
    """ONNX (opset 17, dynamic batch) with the card in its metadata and beside it."""
    import onnx

    network.eval()
    torch.onnx.export(network, (torch.zeros(2, INPUT_FRAMES, network.nodes), torch.zeros(2, INPUT_FRAMES, 4)),
                      str(path), input_names=["poses", "path"], output_names=["future_path"],
                      dynamic_axes={"poses": {0: "batch"}, "path": {0: "batch"}, "future_path": {0: "batch"}},
                      opset_version=17, dynamo=False)
    model = onnx.load(str(path))
    model.metadata_props.add(key="card", value=json.dumps(card))
    onnx.save(model, str(path))
    onnx.checker.check_model(str(path), full_check=True)
    path.with_suffix(".json").write_text(json.dumps(card, indent=1) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mgcn-root-path", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pose-model", type=Path, default=BUNDLED_MODELS / "h36m-small-t10.onnx",
                        help="a pose model whose joints and world transform the root path serves")
    parser.add_argument("--train-folders", nargs="+", default=None, help="default: the dataset's training split")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--batch-size", type=int, default=512)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--stride", type=int, default=2)
    parser.add_argument("--mirror", type=float, default=0.5, help="probability of mirroring a window")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--data-root", type=Path, default=None)
    parser.add_argument("--out", type=Path, required=True, help="folder for NAME.onnx and NAME.json")
    parser.add_argument("--name", default=None, help="default: <dataset>-root-path")
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    pose_card = json.loads(args.pose_model.with_suffix(".json").read_text())
    card = ModelCard.from_dict(pose_card, args.pose_model)
    spec = get_dataset(card.dataset)
    root = args.data_root or default_data_root()
    folders = list(args.train_folders or spec.splits["train"])
    sequences = (load_sequences(spec, folders, root, representation="world", phases=2) if args.train_folders
                 else load_split(spec, "train", root, representation="world", phases=2))  # CMU: held-out files
    windows = Windows([model_frame(s.frames, card) for s in sequences], args.stride)
    swap = get_skeleton(card.skeleton).mirrored_used()
    network = RootPathNet(3 * card.joints)
    optimizer = torch.optim.Adam(network.parameters(), lr=args.lr)
    batches = math.ceil(len(windows.starts) / args.batch_size)
    steps = args.epochs * batches
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, args.lr, total_steps=steps, pct_start=0.05)
    started, log = time.perf_counter(), []
    for epoch in range(1, args.epochs + 1):
        order, total = rng.permutation(windows.starts), 0.0
        network.train()
        for i in range(batches):
            starts = order[i * args.batch_size:(i + 1) * args.batch_size]
            observed_rows, observed, future, body = windows.batch(starts, rng.random(len(starts)) < args.mirror,
                                                                  swap)
            loss = path_error(network(observed_rows, observed), future, body).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
            total += float(loss.detach())
        log.append({"epoch": epoch, "train_path_error_mm": round(total / batches, 3),
                    "seconds": round(time.perf_counter() - started, 1)})
        print(json.dumps(log[-1]), flush=True)
    network.eval()
    validated = load_split(spec, "val", root, representation="world")
    scored = validation(network, spec, card, validated)
    if all((root / spec.directory / folder).is_dir() for folder in spec.splits["test"]):  # CMU has its test files
        scored["test"] = validation(network, spec, card, load_split(spec, "test", root, representation="world"))
    name = args.name or f"{card.dataset}-root-path"
    root_card = {
        "name": name, "format": CARD_FORMAT, "kind": "root_path", "dataset": card.dataset, "skeleton": card.skeleton,
        "joints": card.joints, "input_frames": INPUT_FRAMES, "horizon": HORIZON, "fps": card.fps, "units": "mm",
        "frame": "relative to the last observed root: translation in its heading (mm), heading change (rad)",
        "pose_frame": "the service's world-frame model frame (each frame's root translation and heading removed)",
        "training": {"folders": folders, "windows": int(len(windows.starts)), "arguments": {
            k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}, "log": log,
            "wall_time_s": round(time.perf_counter() - started, 1)},
        "validation": scored | {"held_out": not recordings(validated) & recordings(sequences),
                                "metric": "mean joint distance of the true future body placed on the predicted "
                                          "path against the true path, mm (root included)"},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    export(network, args.out / f"{name}.onnx", root_card)
    print(json.dumps(scored))


if __name__ == "__main__":
    main()
