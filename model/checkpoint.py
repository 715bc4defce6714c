"""Reading and saving training checkpoints, running a network as a numpy predictor (evaluation, export,
training), averaging the weights of runs of one network, and splitting a checkpoint's weights into parts that
travel back from a remote GPU machine."""

from __future__ import annotations

import argparse
import io
from collections.abc import Callable, Collection
from pathlib import Path

import numpy as np
import torch

from model.mgcn import MGCN
from model.presets import MGCNConfig, make_config


def read_checkpoint(path: Path) -> tuple[MGCNConfig, dict]:
    """A checkpoint's network config and its whole saved state (weights, and for last.pt what resuming needs)."""
    network, state = _read(path)
    return network.config, state


def save_atomically(state: dict, path: Path) -> None:
    """torch.save through a file beside `path`, renamed over it once whole: a run killed mid-save (a time limit,
    SIGKILL) keeps its previous checkpoint to resume from, not a torn one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    try:
        torch.save(state, partial)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    partial.replace(path)


def load_checkpoint(path: Path) -> tuple[MGCN, dict]:
    """The network of a checkpoint in eval mode (the weights it was selected with), and its saved state."""
    network, state = _read(path)
    load_weights(network, state["model"])
    return network.eval(), state


def network_of(state: dict) -> MGCN:
    """The network of a checkpoint's state as read_checkpoint gives it, with its selected weights, in eval mode."""
    network = MGCN(make_config("paper", **state["config"]))
    load_weights(network, state["model"])
    return network.eval()


def load_weights(module: torch.nn.Module, weights: dict) -> None:
    """Saved weights into a module: float16 ones (`mgcn-checkpoint weights --half`, `compact`) widened to float32,
    and buffers a compact checkpoint leaves out (rebuilt from the config) kept as the module built them."""
    full = module.state_dict()
    full.update({k: v.to(full[k].dtype) if k in full and v.is_floating_point() else v for k, v in weights.items()})
    module.load_state_dict(full)


RECORD_KEYS = ("config", "dataset", "preset", "epoch", "seconds", "precision", "hardware", "args", "val_mpjpe_mm",
               "averaged_from")  # what a shipped network keeps of its run: its network and how it was trained


def save_weights(checkpoint: Path, out: Path, half: bool = False) -> Path:
    """A checkpoint's selected weights with its training record, and nothing a resume needs (no optimiser,
    schedule or RNG state): what the repository keeps of a shipped network, for fine-tuning. `half` stores
    them in float16 (half the bytes; forecasts move by about 1e-3 of the poses' scale)."""
    network, state = load_checkpoint(checkpoint)
    save_atomically(weights_alone(state, network.state_dict(), half), out)
    return out


def weights_alone(state: dict, weights: dict, half: bool) -> dict:
    """A checkpoint's training record (RECORD_KEYS) with these weights, in float16 where `half`."""
    return {k: state[k] for k in RECORD_KEYS if k in state} | {
        "model": {k: v.half() if half and v.is_floating_point() else v for k, v in weights.items()}}


def _read(path: Path) -> tuple[MGCN, dict]:
    """A freshly initialised network of the checkpoint's config, and the saved state in its layout."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    network = MGCN(make_config("paper", **state["config"]))
    return network, without_cancelled_biases(network, state)


def without_cancelled_biases(network: MGCN, state: dict) -> dict:
    """A checkpoint saved before the network lost its three kinds of bias that got no gradient, in today's
    layout with the same forecasts (to float rounding), so that old runs still score, export and resume.

    Batch norm cancels a graph convolution's bias, and the bias of the STM that feeds an encoding graph
    convolution: in eval mode both only offset the running mean, so they are folded into it. The last bias of
    an attention block's source embedding adds the same score to a whole softmax row: it is dropped. The
    optimiser's per-parameter state, kept by position, loses the same entries.
    """
    names = network.state_dict().keys()
    layouts = [key for key in ("model", "training_model") if state.get(key) is not None]
    if all(state[key].keys() == names for key in layouts):
        return state
    buffers = {name for name, _ in network.named_buffers()}
    old_position = {name: position for position, name in
                    enumerate(name for name in state.get("training_model") or state["model"] if name not in buffers)}
    upgraded = {**state, **{key: _fold_cancelled_biases(state[key], names) for key in layouts}}
    if "optimizer" in state:
        kept = [old_position[name] for name, _ in network.named_parameters()]
        optimizer = state["optimizer"]
        upgraded["optimizer"] = {
            "state": {new: optimizer["state"][old] for new, old in enumerate(kept) if old in optimizer["state"]},
            "param_groups": [{**group, "params": list(range(len(kept)))} for group in optimizer["param_groups"]],
        }
    return upgraded


def _fold_cancelled_biases(weights: dict, names: Collection[str]) -> dict:
    weights = dict(weights)

    def offset_running_mean(layer: str, shift: torch.Tensor) -> None:  # shift: (nodes, features)
        key = f"{layer}.norm.running_mean"
        weights[key] = weights[key] - shift.reshape(-1)  # batch norm's channels run node by node

    for name in [name for name in weights if name not in names]:
        bias = weights.pop(name)
        if name.endswith(".conv.bias"):
            layer = name.removesuffix(".conv.bias")
            offset_running_mean(layer, bias.expand(weights[f"{layer}.conv.adjacency"].shape[0], -1))
        elif name.startswith("stm.down.") and name.endswith(".b_out"):
            layer = f"encode.{name.split('.')[2]}"
            adjacency, weight = weights[f"{layer}.conv.adjacency"], weights[f"{layer}.conv.weight"]
            offset_running_mean(layer, adjacency @ (bias * weight.sum(0)))
        elif ".source_embedding." not in name:
            raise ValueError(f"checkpoint weight {name} is not one of the biases this network no longer has")
    return weights


def torch_predictor(model: torch.nn.Module, device: torch.device,
                    batch: int = 1024) -> Callable[[np.ndarray], np.ndarray]:
    """(windows, 10, J*3) mm -> (windows, horizon, J*3) mm, in eval mode and batches of `batch`."""
    def predict(observed: np.ndarray) -> np.ndarray:
        model.eval()
        with torch.no_grad():
            chunks = [model(torch.from_numpy(observed[i:i + batch]).float().to(device)).cpu().numpy()
                      for i in range(0, len(observed), batch)]
        return np.concatenate(chunks)
    return predict


LEARNED_BUFFERS = ("running_mean", "running_var", "num_batches_tracked")  # the rest are rebuilt from the config


COMPACT_LIMIT_BYTES = 5_000_000  # what a run's checkpoint may weigh in the repository between working days


def compact_checkpoint(checkpoint: Path, out: Path, limit: int = COMPACT_LIMIT_BYTES) -> Path:
    """A run's last.pt small enough to keep in the repository while the run goes on later (the fd96 network:
    about 4 MB): the live and averaged weights in float16 without the buffers the network rebuilds from its
    config, and no optimiser state, which `mgcn-train --resume` rebuilds with a warm-up. The schedule, the RNG,
    the recipe and the place inside a stopped epoch are kept. Where both copies of the weights exceed `limit`,
    only the averaged one is kept, and the resumed run's live weights start from it."""
    network, state = _read(checkpoint)
    learned = {name for name, _ in network.named_parameters()} | {
        name for name, _ in network.named_buffers() if name.endswith(LEARNED_BUFFERS)}

    def small(weights: dict) -> dict:
        return {k: v.half() if v.is_floating_point() else v for k, v in weights.items() if k in learned}

    kept = {k: v for k, v in state.items() if k != "optimizer"}
    kept["model"] = small(state["model"])
    if state.get("training_model") is not None:
        kept["training_model"] = small(state["training_model"])
    size = _saved_bytes(kept)
    if size > limit and kept.get("training_model") is not None:
        print(f"both weight copies exceed {limit:,} bytes: the live weights resume from their average")
        kept["training_model"] = None
        size = _saved_bytes(kept)
    if size > limit:
        raise ValueError(f"{checkpoint}: its averaged weights alone take {size:,} bytes, over {limit:,}")
    save_atomically(kept, out)
    return out


def _saved_bytes(state: dict) -> int:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getbuffer().nbytes


SOUP_KEYS = ("config", "dataset", "preset")  # what an average of runs shares with them: its network


def average_checkpoints(paths: list[Path], out: Path) -> Path:
    """One checkpoint whose evaluation weights (batch norm's running statistics included) are the mean of these
    runs' ("a model soup"): one pass a window, where an ensemble of the same runs costs one pass each. Only
    runs of one network config average (dropout aside, which has no weights). The soup keeps what names its
    network (the first run's config, dataset and preset) and `averaged_from`, but no run's training record
    (epoch, wall time, arguments, validation score): those describe one member, not the average, and an
    export's card gathers each member's own from `averaged_from`."""
    if len(paths) < 2:
        raise ValueError("averaging needs at least two checkpoints")
    configs, states = zip(*(read_checkpoint(path) for path in paths))
    differing = sorted({field for config in configs[1:] for field, value in config.to_dict().items()
                        if field != "dropout" and configs[0].to_dict()[field] != value})
    if differing:
        raise ValueError(f"these checkpoints are of different networks (they differ in {', '.join(differing)})")
    first = states[0]["model"]
    mean = {name: (torch.stack([state["model"][name].double() for state in states]).mean(0).to(value.dtype)
                   if value.is_floating_point() else value) for name, value in first.items()}
    network = {k: states[0][k] for k in SOUP_KEYS if k in states[0]}
    torch.save({**network, "model": mean, "averaged_from": [str(path) for path in paths]}, out)
    return out


PART_BYTES = 15 * 2**20  # parts of at most 15 MiB, for transfers that limit file size


def split_checkpoint(path: Path, folder: Path, part_bytes: int = PART_BYTES) -> list[Path]:
    """A checkpoint's evaluation weights in float16, in parts of at most 15 MiB, for transfers that limit file size
    (`paper` is 89 MB in float32); join_checkpoint puts them together again."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    buffer = io.BytesIO()
    torch.save(weights_alone(state, state["model"], half=True), buffer)
    data = buffer.getvalue()
    folder.mkdir(parents=True, exist_ok=True)
    parts = []
    for index, start in enumerate(range(0, len(data), part_bytes)):
        part = folder / f"{path.stem}.part{index}"
        part.write_bytes(data[start:start + part_bytes])
        parts.append(part)
    return parts


def join_checkpoint(parts: list[Path], out: Path) -> Path:
    """The parts of split_checkpoint -> a checkpoint with float32 weights that load_checkpoint reads."""
    ordered = sorted(parts, key=lambda p: int(p.suffix.removeprefix(".part")))
    state = torch.load(io.BytesIO(b"".join(p.read_bytes() for p in ordered)), map_location="cpu", weights_only=False)
    state["model"] = {k: v.float() if v.is_floating_point() else v for k, v in state["model"].items()}
    torch.save(state, out)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mgcn-checkpoint", description="Keep a checkpoint's weights alone, "
                                     "average the weights of runs of one network, or split a checkpoint's weights "
                                     "(float16) into parts of at most 15 MiB, for transfers that limit file size, or "
                                     "join them.")
    commands = parser.add_subparsers(dest="command", required=True)
    split = commands.add_parser("split")
    split.add_argument("checkpoint", type=Path)
    split.add_argument("folder", type=Path)
    join = commands.add_parser("join")
    join.add_argument("parts", type=Path, nargs="+")
    join.add_argument("--out", type=Path, required=True)
    compact = commands.add_parser("compact", help="a run's last.pt in float16 without optimiser state, to resume")
    compact.add_argument("checkpoint", type=Path)
    compact.add_argument("--out", type=Path, required=True)
    weights = commands.add_parser("weights", help="a checkpoint's weights and training record alone")
    weights.add_argument("checkpoint", type=Path)
    weights.add_argument("--out", type=Path, required=True)
    weights.add_argument("--half", action="store_true", help="store the weights in float16")
    average = commands.add_parser("average")
    average.add_argument("checkpoints", type=Path, nargs="+")
    average.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.command == "average":
        try:
            print(average_checkpoints(args.checkpoints, args.out))
        except ValueError as error:
            parser.error(str(error))
    elif args.command == "compact":
        try:
            print(compact_checkpoint(args.checkpoint, args.out))
        except ValueError as error:
            parser.error(str(error))
    elif args.command == "weights":
        print(save_weights(args.checkpoint, args.out, args.half))
    elif args.command == "split":
        for part in split_checkpoint(args.checkpoint, args.folder):
            print(part)
    else:
        print(join_checkpoint(args.parts, args.out))


if __name__ == "__main__":
    main()
