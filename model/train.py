"""mgcn-train: train MGCN on Human3.6M or CMU mocap, selecting the best checkpoint on validation."""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.data import default_data_root, get_dataset, load_split
from model.evaluation import evaluate
from model.mgcn import MGCN
from model.presets import PRESETS, make_config
from model.windows import INPUT_FRAMES, training_windows


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="mgcn-train",
        description="Train MGCN (10 observed frames -> horizon future frames, 25 fps, mm). "
                    "Writes last.pt (resumable), best.pt (best validation MPJPE) and log.jsonl to --out.",
    )
    parser.add_argument("--dataset", choices=["h36m", "cmu"], default="h36m")
    parser.add_argument("--horizon", type=int, choices=[10, 25], default=10, help="future frames to predict")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--override", action="append", default=[], metavar="FIELD=VALUE",
                        help="config override, e.g. stm=mean, cross_scale=false, decoder=parallel")
    parser.add_argument("--epochs", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--lr-decay", type=float, default=0.96, help="multiplied in every --decay-every epochs")
    parser.add_argument("--decay-every", type=int, default=2)
    parser.add_argument("--clip", type=float, default=1.0, help="gradient norm clip")
    parser.add_argument("--stride", type=int, default=1, help="frames between training windows")
    parser.add_argument("--actions", nargs="*", default=None, help="train on these actions only")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-minutes", type=float, default=None, help="stop (resumably) after this budget")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="CPU threads for PyTorch")
    parser.add_argument("--data-root", type=Path, default=None, help="default: $MGCN_DATA_ROOT or ../shared/data")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--resume", action="store_true", help="continue from --out/last.pt")
    parser.add_argument("--resume-lr", type=float, default=None,
                        help="with --resume: continue the decay schedule from this learning rate instead")
    return parser.parse_args(argv)


def _parse_override(text: str) -> tuple[str, object]:
    name, _, value = text.partition("=")
    lowered = value.lower()
    if lowered in ("true", "false"):
        return name, lowered == "true"
    for cast in (int, float):
        try:
            return name, cast(value)
        except ValueError:
            pass
    return name, value


def _stack_used(sequences, used: list[int]) -> tuple[torch.Tensor, list[int]]:
    """All sequences' used joints as one (frames, J*3) tensor, plus each sequence's first row."""
    parts = [s.positions[:, used].reshape(len(s.positions), -1) for s in sequences]
    offsets = np.cumsum([0] + [len(p) for p in parts[:-1]]).tolist()
    return torch.from_numpy(np.concatenate(parts)), offsets


def mpjpe_loss(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean per-joint position error in mm over every frame and joint: the paper's training loss."""
    return (predicted - target).unflatten(-1, (-1, 3)).norm(dim=-1).mean()


def validation_score(results: dict) -> float:
    """The selection metric: 256-window average over actions and horizons, used joints, mm."""
    average = results["256"]["average"]["model"]["used"]
    return float(np.mean(list(average.values())))


def torch_predictor(model: MGCN, device: torch.device, batch: int = 1024):
    def predict(observed: np.ndarray) -> np.ndarray:
        model.eval()
        with torch.no_grad():
            chunks = [model(torch.from_numpy(observed[i:i + batch]).float().to(device)).cpu().numpy()
                      for i in range(0, len(observed), batch)]
        return np.concatenate(chunks)
    return predict


def train(args: argparse.Namespace) -> Path:
    torch.set_num_threads(max(1, args.threads))
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    spec = get_dataset(args.dataset)
    args.out.mkdir(parents=True, exist_ok=True)
    last_path, best_path, log_path = args.out / "last.pt", args.out / "best.pt", args.out / "log.jsonl"

    if args.resume and last_path.exists():
        state = torch.load(last_path, map_location="cpu", weights_only=False)
        config = make_config("paper", **state["config"])
        preset = state.get("preset", args.preset)
        print(f"resuming {last_path} after epoch {state['epoch']}")
    else:
        state, preset = None, args.preset
        overrides = dict(_parse_override(o) for o in args.override)
        config = make_config(args.preset, skeleton=spec.skeleton.name, horizon=args.horizon, **overrides)
        log_path.unlink(missing_ok=True)

    root = args.data_root or default_data_root()
    train_sequences = load_split(spec, "train", root, args.actions)
    val_sequences = load_split(spec, "val", root)
    used = list(spec.skeleton.used_joints)
    frames, offsets = _stack_used(train_sequences, used)
    frames = frames.to(device)
    length = config.sequence_frames
    windows = training_windows(train_sequences, length, args.stride)
    starts = torch.tensor([offsets[i] + s for i, s in windows], device=device)
    steps = torch.arange(length, device=device)

    model = MGCN(config).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=args.decay_every, gamma=args.lr_decay)
    first_epoch, best_score, elapsed_before = 1, math.inf, 0.0
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        first_epoch, best_score, elapsed_before = state["epoch"] + 1, state["best_score"], state["seconds"]
        torch.set_rng_state(state["rng"])
        if args.resume_lr is not None:
            for group in optimizer.param_groups:
                group["lr"] = args.resume_lr
            scheduler.base_lrs = [args.resume_lr for _ in scheduler.base_lrs]

    started = time.monotonic()
    budget_s = args.max_minutes * 60 if args.max_minutes else math.inf
    generator = torch.Generator(device="cpu").manual_seed(args.seed)
    print(f"{len(windows)} training windows of {length} frames, {sum(p.numel() for p in model.parameters())} "
          f"parameters, device {device}")
    for epoch in range(first_epoch, args.epochs + 1):
        model.train()
        order = torch.randperm(len(starts), generator=generator).to(device)
        batches = range(0, len(order), args.batch_size)
        total, count, stopped_early = 0.0, 0, False
        with tqdm(batches, desc=f"epoch {epoch}", unit="batch", leave=False) as progress:
            for first in progress:
                target = frames[starts[order[first:first + args.batch_size]][:, None] + steps]
                loss = mpjpe_loss(model.forward_sequence(target[:, :INPUT_FRAMES]), target)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
                optimizer.step()
                total, count = total + loss.item() * len(target), count + len(target)
                progress.set_postfix(loss_mm=f"{total / count:.2f}")
                if time.monotonic() - started > budget_s:
                    stopped_early = True
                    break
        scheduler.step()
        results = evaluate(torch_predictor(model, device), spec, val_sequences, config.horizon, ("256",))
        score = validation_score(results)
        seconds = elapsed_before + time.monotonic() - started
        record = {"epoch": epoch, "train_mpjpe_mm": total / max(count, 1), "val_mpjpe_mm": score,
                  "val_by_ms": results["256"]["average"]["model"]["full"], "lr": optimizer.param_groups[0]["lr"],
                  "seconds": round(seconds, 1), "complete": not stopped_early}
        with log_path.open("a") as log:
            log.write(json.dumps(record) + "\n")
        print(json.dumps(record))
        checkpoint = {
            "config": config.to_dict(), "dataset": spec.name, "preset": preset, "model": model.state_dict(),
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "epoch": epoch,
            "best_score": min(best_score, score), "seconds": seconds, "rng": torch.get_rng_state(),
            "hardware": f"{device.type}: {torch.cuda.get_device_name() if device.type == 'cuda' else platform.processor() or platform.machine()}, {args.threads} threads",
            "args": {k: str(v) for k, v in vars(args).items()},
        }
        if score < best_score:
            best_score = score
            torch.save({**checkpoint, "val_mpjpe_mm": score}, best_path)
        torch.save(checkpoint, last_path)
        if stopped_early:
            print(f"stopped after the {args.max_minutes}-minute budget; resume with --resume")
            break
    return best_path


def main(argv: list[str] | None = None) -> None:
    train(parse_args(argv))


if __name__ == "__main__":
    main()
