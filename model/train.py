"""mgcn-train: train MGCN on Human3.6M or CMU mocap, selecting the best checkpoint on validation."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import os
import platform
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from model.batches import MAX_SPEED, TrainingWindows
from model.checkpoint import load_weights, network_of, read_checkpoint, save_atomically, torch_predictor
from model.data import DatasetSpec, default_data_root, get_dataset, load_split
from model.data.cache import cached_dataset, load_cached_split
from model.data.expmap_text import FRAME_STEP
from model.evaluate import ensemble_predictor
from model.evaluation import evaluate, scorer
from model.mgcn import MGCN
from model.parallel import Replica, resolve_processes, run_replicated
from model.presets import PRESETS, MGCNConfig, make_config
from model.training import (
    PRECISION_CHOICES,
    Augmenter,
    Recipe,
    Teacher,
    WeightAverage,
    make_optimizer,
    make_train_step,
    resolve_precision,
)
from model.transfer import transfer_weights

SCHEDULES = ("step", "cosine")
RESUME_WARMUP_STEPS = 200  # after a compact checkpoint (no Adam moments): the rate ramps up again
DEFAULT_EPOCHS = 100


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="mgcn-train",
        description="Train MGCN (10 observed frames -> horizon future frames, 25 fps, mm). "
                    "Writes last.pt (resumable), best.pt (best validation MPJPE) and log.jsonl to --out.",
    )
    parser.add_argument("--dataset", choices=["h36m", "cmu"], default="h36m")
    parser.add_argument("--horizon", type=int, choices=[10, 25], default=10, help="future frames to predict")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--representation", choices=["positions", "expmap"], default="positions",
                        help="joint positions (MPJPE loss) or joint angles as exp-maps (the paper's MAE loss)")
    parser.add_argument("--frame", choices=["model", "upright"], default="model",
                        help="positions in the model frame (the root's whole rotation removed) or upright (each "
                             "frame's root translation and heading removed, tilt kept: world-frame requests)")
    parser.add_argument("--override", action="append", default=[], metavar="FIELD=VALUE",
                        help="config override, e.g. stm=mean, cross_scale=false, decoder=parallel")
    parser.add_argument("--epochs", type=int, default=None,
                        help="default 100; with --resume, the run's own unless given (to extend it)")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--schedule", choices=sorted(SCHEDULES), default="step",
                        help="step: x --lr-decay every --decay-every epochs (the paper); "
                             "cosine: from --lr to 0 over --epochs")
    parser.add_argument("--lr-decay", type=float, default=0.96, help="step schedule: factor per --decay-every epochs")
    parser.add_argument("--decay-every", type=int, default=2)
    parser.add_argument("--clip", type=float, default=1.0, help="gradient norm clip")
    parser.add_argument("--weight-decay", type=float, default=0.0,
                        help="AdamW's decoupled weight decay on the weight matrices (0: plain Adam, the paper's)")
    parser.add_argument("--velocity-weight", type=float, default=0.0,
                        help="add this times the MPJPE of frame-to-frame velocities to the loss")
    parser.add_argument("--observed-weight", type=float, default=1.0,
                        help="loss weight of each observed frame's reconstruction against 1 for a future frame "
                             "(1: the paper's loss over all frames; 0: the future only)")
    parser.add_argument("--reverse", type=float, default=0.0, help="probability of playing a window backwards")
    parser.add_argument("--mirror", type=float, default=0.0, help="probability of a left/right mirrored window")
    parser.add_argument("--ema", type=float, default=0.0,
                        help="decay of an exponential moving average of the weights (0: off); "
                             "validation and checkpoints then use the average")
    parser.add_argument("--stride", type=int, default=1,
                        help="frames between training windows (50 fps frames with --speed)")
    parser.add_argument("--phases", type=int, choices=range(1, FRAME_STEP + 1), default=1,
                        help="2: train on both 25 fps samplings of each 50 fps recording (twice the windows)")
    parser.add_argument("--speed", type=float, default=0.0,
                        help=f"play each window at a random rate in [1 - SPEED, 1 + SPEED] of its recording's, "
                             f"read from the 50 fps frames (needs --phases 2; at most {MAX_SPEED}; 0: off)")
    parser.add_argument("--actions", nargs="*", default=None, help="train on these actions only")
    parser.add_argument("--train-folders", nargs="+", default=None, metavar="FOLDER",
                        help="train on these folders of the dataset (Human3.6M subjects, e.g. S1 S6 S7 S8 S9 S11) "
                             "instead of its training split; validation stays on its validation split")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-minutes", type=float, default=None, help="stop (resumably) after this budget")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="CPU threads for PyTorch, in all")
    parser.add_argument("--processes", default="auto",
                        help="data-parallel processes, --threads shared among them: each takes an equal share of "
                             "every batch, and their gradients are averaged. auto: 2 on a CPU given 2 or more "
                             "threads (faster than one process on the 2-core CPUs measured), else 1")
    parser.add_argument("--precision", choices=PRECISION_CHOICES, default="auto",
                        help="auto: bf16 autocast where the CPU or GPU has a bf16 matrix unit, else fp32")
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=False,
                        help="torch.compile the forward and backward pass (slower on the CPUs measured: "
                             "python -m bench.train_step)")
    parser.add_argument("--data-root", type=Path, default=None, help="default: $MGCN_DATA_ROOT or ../shared/data")
    parser.add_argument("--data-cache", type=Path, default=None,
                        help="train from a float16 cache (mgcn-cache) instead of the raw data, e.g. on a GPU machine")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--resume", action="store_true", help="continue from --out/last.pt")
    parser.add_argument("--init", type=Path, default=None,
                        help="start from this checkpoint's weights (its network config), with a fresh optimiser and "
                             "schedule: fine-tuning; from another dataset's network, its sizes and the weights of the "
                             "joints both skeletons share (model.transfer)")
    parser.add_argument("--teacher", type=Path, action="append", default=[],
                        help="distil from this model (.onnx or .pt; repeat for an ensemble, forecasts averaged)")
    parser.add_argument("--teacher-weight", type=float, default=1.0,
                        help="with --teacher: weight of the loss against the teacher's future frames")
    parser.add_argument("--resume-lr", type=float, default=None,
                        help="with --resume: scale the rest of the schedule so that it continues from this rate")
    args = parser.parse_args(argv)
    if args.observed_weight < 0:
        parser.error("--observed-weight must be 0 or more")
    if not 0 <= args.speed <= MAX_SPEED:
        parser.error(f"--speed must be between 0 and {MAX_SPEED}")
    if args.speed and args.phases != FRAME_STEP:
        parser.error(f"--speed reads windows between the 50 fps frames: give --phases {FRAME_STEP} too")
    return args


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


# What a resumed run takes from its checkpoint, so that it goes on with the recipe it started with (the network
# itself comes from the checkpoint's config; its preset arguments are restored so that the run's record, and the
# card of a model exported from it, say how it was made).
RESUMED_ARGUMENTS = ("dataset", "horizon", "representation", "frame", "override", "batch_size", "lr", "schedule",
                     "lr_decay", "decay_every", "clip", "weight_decay", "velocity_weight", "observed_weight",
                     "reverse", "mirror", "ema", "stride", "phases", "speed", "actions", "train_folders", "seed",
                     "teacher", "teacher_weight")


def restore_recipe(args: argparse.Namespace, saved: dict) -> None:
    """Sets the recipe's arguments to a checkpoint's; a differing one on the command line is reported, not used.
    The number of epochs is the run's own unless given, so a run can be extended."""
    if args.epochs is None:
        args.epochs = int(saved["epochs"])
    for name in RESUMED_ARGUMENTS:
        if name not in saved:
            continue
        value, current = saved[name], getattr(args, name)
        if isinstance(value, str) and not isinstance(current, str):  # checkpoints that stored every value as text
            value = ast.literal_eval(value)
        if current != value:
            print(f"resuming with the run's {name}={value!r} (not {current!r})")
            setattr(args, name, value)


def schedule_factor(kind: str, step: int, steps_per_epoch: int, args: argparse.Namespace) -> float:
    """Learning-rate multiplier after `step` optimiser steps."""
    epochs_done = step / steps_per_epoch
    if kind == "step":
        return args.lr_decay ** math.floor(epochs_done / args.decay_every)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, epochs_done / args.epochs)))


# The selection metric per representation: used-joint MPJPE (mm) or Euler MAE (rad); and the 32-joint one logged
SELECTED = {"positions": "used", "expmap": "mae"}
LOGGED = {"positions": "full", "expmap": "mae"}
VALIDATION_KEY = {"positions": "val_mpjpe_mm", "expmap": "val_mae_rad"}  # the log's field; its unit names the loss's


def validation_score(results: dict, protocol: str, representation: str = "positions") -> float:
    """The validation protocol's average over actions and horizons of the selection metric."""
    average = results[protocol]["average"]["model"][SELECTED[representation]]
    return float(np.mean(list(average.values())))


def _plain(value: object) -> object:
    """An argument as a checkpoint stores it: paths as text."""
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return str(value) if isinstance(value, Path) else value


def ensemble_teacher(paths: list[Path | str], horizon: int, device: torch.device, threads: int) -> Teacher:
    """The mean forecast of trained models (ONNX or checkpoints) over the student's horizon, for distillation."""
    try:
        predict, _ = ensemble_predictor([Path(p) for p in paths], horizon, threads)
    except ValueError as error:
        raise SystemExit(f"teacher: {error}") from None

    def teach(observed: torch.Tensor) -> torch.Tensor:
        forecast = predict(observed.float().cpu().numpy())
        return torch.from_numpy(forecast.astype(np.float32)).to(device)
    return teach


@contextmanager
def stop_requests() -> Iterator[list[int]]:
    """Turns SIGTERM and SIGINT into a request to stop after the current batch, so that a run stopped by
    hand (or by a scheduler) still validates and writes a resumable last.pt; the list holds the signals
    received. The previous handlers come back on exit."""
    received: list[int] = []
    stopping = (signal.SIGTERM, signal.SIGINT)
    previous = {s: signal.signal(s, lambda number, _frame: received.append(number)) for s in stopping}
    try:
        yield received
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


def _resumed_run(args: argparse.Namespace) -> tuple[MGCNConfig, dict] | None:
    """The network and last.pt of the run being resumed, with the recipe's arguments set to the run's own (the
    dataset included); None for a run that starts here."""
    last_path = args.out / "last.pt"
    if not (args.resume and last_path.exists()):
        args.epochs = args.epochs or DEFAULT_EPOCHS
        return None
    config, state = read_checkpoint(last_path)
    restore_recipe(args, state["args"])
    where = (f"in epoch {state['epoch']} after its batch {state['next_batch']}" if state.get("next_batch")
             else f"after epoch {state['epoch']}")
    print(f"resuming {last_path} {where}")
    return config, state


def _network(args: argparse.Namespace, spec: DatasetSpec) -> tuple[MGCNConfig, str, dict | None]:
    """A new run's network and preset, with the checkpoint it fine-tunes from (--init), if any."""
    if args.init is not None:  # fine-tuning: the checkpoint's network and weights, a fresh optimiser
        config, initial = read_checkpoint(args.init)
        if args.override or config.horizon != args.horizon:
            raise SystemExit(f"--init {args.init} fixes the network ({initial['dataset']}, horizon "
                             f"{config.horizon}); give its --horizon and no --override")
        if initial["dataset"] != spec.name:  # another skeleton's network: its sizes, shared joints' weights
            config = dataclasses.replace(config, skeleton=spec.skeleton.name)
        return config, initial.get("preset", args.preset), initial
    overrides = dict(_parse_override(o) for o in args.override)
    config = make_config(args.preset, skeleton=spec.skeleton.name, horizon=args.horizon,
                         representation=args.representation, **overrides)
    return config, args.preset, None


def training_spec(args: argparse.Namespace) -> DatasetSpec:
    """The dataset, with --train-folders as its training split where given."""
    spec = get_dataset(args.dataset)
    if not args.train_folders:
        return spec
    if args.data_cache is not None:
        raise SystemExit("the data cache holds the standard training split; give --train-folders with the raw data")
    return dataclasses.replace(spec, splits={**spec.splits, "train": tuple(args.train_folders)})


def _sequences(args: argparse.Namespace, spec: DatasetSpec, representation: str) -> tuple[list, list]:
    """The training and validation sequences, from the raw data or from mgcn-cache's float16 cache (a machine
    without the raw data, e.g. a GPU machine)."""
    if args.data_cache is None:
        root = args.data_root or default_data_root()
        return (load_split(spec, "train", root, args.actions, representation, args.phases),
                load_split(spec, "val", root, representation=representation))
    if representation != "positions":
        raise SystemExit(f"the data cache holds model-frame positions; train {representation} from the raw data")
    if cached_dataset(args.data_cache) != spec.name:
        raise SystemExit(f"{args.data_cache} caches {cached_dataset(args.data_cache)}, not {spec.name}")
    if args.phases != 1:
        raise SystemExit("the data cache holds one 25 fps sampling; give --phases 1, or train from the raw data")
    return load_cached_split(args.data_cache, "train", args.actions), load_cached_split(args.data_cache, "val")


@dataclass
class EpochProgress:
    """Where a run stands inside an epoch. A run stopped between two batches saves it in last.pt and resumes
    at the next batch of the same shuffled order, so a stop costs no training. The order is kept as the shuffling
    generator's state it was drawn from (5 KB, where the order itself is 1.4 MB for Human3.6M), so that a compact
    checkpoint keeps it too."""

    epoch: int
    order: torch.Tensor  # the epoch's shuffled window indices
    shuffle_state: torch.Tensor  # the generator's state the order was drawn from
    next_batch: int = 0
    loss_total: float = 0.0  # the summed training loss of its batches so far, and their windows
    windows: int = 0

    @classmethod
    def shuffled(cls, epoch: int, windows: int, generator: torch.Generator, device: torch.device) -> EpochProgress:
        """A new epoch in an order drawn from the run's generator."""
        state = generator.get_state()
        return cls(epoch, torch.randperm(windows, generator=generator).to(device), state)

    def saved(self, steps_per_epoch: int) -> dict:
        """What last.pt keeps of it: nothing once the epoch is complete."""
        if self.next_batch >= steps_per_epoch:
            return {}
        return {"next_batch": self.next_batch, "shuffle_state": self.shuffle_state,
                "epoch_windows": len(self.order), "epoch_loss": [self.loss_total, self.windows]}


def _resumed_progress(state: dict | None, windows: int, device: torch.device) -> EpochProgress | None:
    """The epoch a checkpoint stopped inside, if it did (checkpoints from before mid-epoch resumes have none).
    If the training set no longer has that epoch's number of windows (the data changed on disk), or the
    checkpoint predates kept shuffle states, its order is void: None, and the caller starts that epoch over."""
    if state is None or not state.get("next_batch"):
        return None
    stopped_with = state.get("epoch_windows")
    if stopped_with != windows:
        print(f"the training set now has {windows} windows, not the {stopped_with} of stopped epoch {state['epoch']}: "
              "the epoch starts over")
        return None
    generator = torch.Generator().set_state(state["shuffle_state"])
    loss_total, seen = state["epoch_loss"]
    progress = EpochProgress.shuffled(state["epoch"], windows, generator, device)
    return dataclasses.replace(progress, next_batch=state["next_batch"], loss_total=loss_total, windows=seen)


def _restore(state: dict, args: argparse.Namespace, replica: Replica, model: MGCN, optimizer: torch.optim.Optimizer,
             scheduler: torch.optim.lr_scheduler.LRScheduler, average: WeightAverage | None,
             generator: torch.Generator) -> float:
    """Puts a resumed run's weights, optimiser, schedule and RNG back; returns the schedule's scale (which
    --resume-lr changes, and later resumes keep)."""
    live = state.get("training_model")
    if live is None and state.get("averaged_steps"):
        print("the checkpoint keeps the averaged weights alone: the live weights start from them")
    load_weights(model, live or state["model"])
    scheduler.load_state_dict(state["scheduler"])
    if "optimizer" in state:
        optimizer.load_state_dict(state["optimizer"])
    else:  # a compact checkpoint: Adam's moments start again, under a warm-up of the scheduled rate
        print(f"the optimiser's state is rebuilt: the learning rate warms up over {RESUME_WARMUP_STEPS} steps")
        warmup_from = scheduler.last_epoch
        schedule = scheduler.lr_lambdas[0]
        scheduler.lr_lambdas = [
            lambda step: schedule(step) * min(1.0, (step - warmup_from + 1) / RESUME_WARMUP_STEPS)]
        for group, base in zip(optimizer.param_groups, scheduler.base_lrs):
            group["lr"] = base * scheduler.lr_lambdas[0](scheduler.last_epoch)
    if average is not None and state.get("averaged_steps"):
        load_weights(average.module, state["model"])
        average.updates = state["averaged_steps"]
    saved_rng = state.get("rng_ranks", [state["rng"]])  # a process the run did not have keeps its fresh seed
    if replica.rank < len(saved_rng):
        torch.set_rng_state(saved_rng[replica.rank])
    if "generator" in state:
        generator.set_state(state["generator"])
    lr_scale = state.get("lr_scale", 1.0)
    if args.resume_lr is not None:
        lr_scale *= args.resume_lr / optimizer.param_groups[0]["lr"]
        for group in optimizer.param_groups:
            group["lr"] = args.resume_lr
    return lr_scale


class Run:
    """One process's part of a run: the network, its optimiser, schedule, average and RNG, and the epoch loop.
    The leader (the only process without data parallelism) validates and saves."""

    def __init__(self, args: argparse.Namespace, replica: Replica) -> None:
        self.args, self.replica = args, replica
        self.threads = max(1, args.threads // replica.world)
        torch.set_num_threads(self.threads)
        torch.manual_seed(args.seed)
        self.device = device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.last_path, self.best_path = args.out / "last.pt", args.out / "best.pt"
        self.log_path = args.out / "log.jsonl"
        resumed = _resumed_run(args)
        self.spec = spec = training_spec(args)
        if resumed is not None:
            self.config, state = resumed
            self.preset, initial = state.get("preset", args.preset), None
        else:
            state = None
            self.config, self.preset, initial = _network(args, spec)
        self.representation = representation = self.config.representation
        self.loss_label = "loss_" + VALIDATION_KEY[representation].rsplit("_", 1)[1]
        if representation == "expmap" and args.mirror:
            raise SystemExit("mirroring is defined for positions only; give --mirror 0 for an angle model")
        if representation == "expmap" and args.speed:
            raise SystemExit("a speed range interpolates positions; give --speed 0 for an angle model")
        if args.frame == "upright" and representation != "positions":
            raise SystemExit("--frame upright is for position models")
        data = "upright" if args.frame == "upright" else representation
        train_sequences, self.val_sequences = _sequences(args, spec, data)
        args.out.mkdir(parents=True, exist_ok=True)  # only once the data is there: a failed start leaves nothing
        if state is None:
            self.log_path.unlink(missing_ok=True)
        self.windows = TrainingWindows.build(train_sequences, scorer(spec, representation),
                                             self.config.sequence_frames, args.stride, device, args.speed)

        self.model = model = MGCN(self.config).to(device)
        if not replica.leader:  # the same initial weights everywhere, other dropout masks than the leader's
            torch.manual_seed(args.seed + replica.rank)
        if initial is not None and initial["dataset"] != spec.name:
            shared = transfer_weights(network_of(initial), model)
            print(f"started from {args.init} ({initial['dataset']}): {shared:.0%} of the weights, by shared joint")
        elif initial is not None:
            load_weights(model, initial["model"])  # a compact or half checkpoint too
        teacher = ensemble_teacher(args.teacher, self.config.horizon, device, self.threads) if args.teacher else None
        recipe = Recipe(velocity_weight=args.velocity_weight, observed_weight=args.observed_weight,
                        reverse_probability=args.reverse,
                        mirror_probability=args.mirror, clip=args.clip,
                        teacher_weight=args.teacher_weight if teacher is not None else 0.0)
        self.augment = Augmenter(spec.skeleton, recipe, device)
        self.precision = resolve_precision(args.precision, device)
        self.optimizer = make_optimizer(model, args.lr, args.weight_decay)
        batch_size = min(args.batch_size, len(self.windows))
        self.batch_size = batch_size - batch_size % replica.world
        self.steps_per_epoch = len(self.windows) // self.batch_size  # the last partial batch is dropped
        self.lr_scale = 1.0
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer,
            lambda step: self.lr_scale * schedule_factor(args.schedule, step, self.steps_per_epoch, args))
        self.average = WeightAverage(model, args.ema) if args.ema and replica.leader else None
        self.generator = torch.Generator(device="cpu").manual_seed(args.seed)
        self.first_epoch, self.best_score, self.elapsed_before = 1, math.inf, 0.0
        if state is not None:
            self.lr_scale = _restore(state, args, replica, model, self.optimizer, self.scheduler, self.average,
                                     self.generator)
            self.best_score, self.elapsed_before = state["best_score"], state["seconds"]
            # a stopped epoch goes on (or starts over, without its order); a finished one is followed by the next
            self.first_epoch = state["epoch"] if state.get("next_batch") else state["epoch"] + 1
        self.progress = _resumed_progress(state, len(self.windows), device)
        self.step = make_train_step(model, self.optimizer, recipe, self.precision, args.compile, teacher,
                                    replica.average)
        self.evaluated = self.average.module if self.average is not None else model
        self.started = time.monotonic()

    def _validate(self, model: nn.Module) -> tuple[dict, float]:
        validation = (self.spec.validation_protocol,)
        results = evaluate(torch_predictor(model, self.device), self.spec, self.val_sequences, self.config.horizon,
                           validation, representation=self.representation)
        return results, validation_score(results, self.spec.validation_protocol, self.representation)

    def validate_and_save(self, progress: EpochProgress, rng_ranks: list[torch.Tensor]) -> None:
        """Scores the evaluated weights (and the live ones, under an average), logs, and writes best.pt and
        last.pt."""
        torch.set_num_threads(max(1, self.args.threads))
        results, score = self._validate(self.evaluated)
        seconds = self.elapsed_before + time.monotonic() - self.started
        key = VALIDATION_KEY[self.representation]
        record = {"epoch": progress.epoch,
                  "train_" + self.loss_label: progress.loss_total / max(progress.windows, 1), key: score,
                  "val_by_ms": results[self.spec.validation_protocol]["average"]["model"][LOGGED[self.representation]],
                  "lr": self.optimizer.param_groups[0]["lr"],
                  "seconds": round(seconds, 1), "complete": progress.next_batch >= self.steps_per_epoch}
        if self.average is not None:  # what the average gains over the live weights, measured every epoch
            record[key.replace("val_", "val_live_")] = self._validate(self.model)[1]
        torch.set_num_threads(self.threads)
        with self.log_path.open("a") as log:
            log.write(json.dumps(record) + "\n")
        print(json.dumps(record))
        # best.pt holds what evaluation and export need; last.pt adds what resuming needs.
        device = self.device
        processor = (torch.cuda.get_device_name() if device.type == "cuda"
                     else platform.processor() or platform.machine())
        weights = {
            "config": self.config.to_dict(), "dataset": self.spec.name, "preset": self.preset,
            "model": self.evaluated.state_dict(), "epoch": progress.epoch, "seconds": seconds,
            "precision": self.precision,
            "hardware": f"{device.type}: {processor}, {self.replica.world} x {self.threads} threads",
            "args": {k: _plain(v) for k, v in vars(self.args).items()},
        }
        average = self.average
        resumable = {
            **weights, "training_model": self.model.state_dict() if average is not None else None,
            "averaged_steps": average.updates if average is not None else 0,
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
            "lr_scale": self.lr_scale, "best_score": min(self.best_score, score), "rng": torch.get_rng_state(),
            "generator": self.generator.get_state(), "rng_ranks": rng_ranks, **progress.saved(self.steps_per_epoch),
        }
        if score < self.best_score:
            self.best_score = score
            save_atomically({**weights, key: score}, self.best_path)
        save_atomically(resumable, self.last_path)

    def train_epoch(self, progress: EpochProgress, stop_requested: Callable[[], bool]) -> bool:
        """Trains the epoch from its next batch; True when it stopped early (every process stops at the same
        batch, by a vote)."""
        self.model.train()
        with tqdm(range(progress.next_batch, self.steps_per_epoch), desc=f"epoch {progress.epoch}", unit="batch",
                  leave=False, mininterval=10, disable=not self.replica.leader, initial=progress.next_batch,
                  total=self.steps_per_epoch) as bar:
            for index in bar:
                # every process builds and augments the whole batch (one shuffling and augmentation RNG), then
                # trains on its share
                indices = progress.order[index * self.batch_size:(index + 1) * self.batch_size]
                batch = self.windows.batch(indices, self.generator)
                loss = self.step(self.replica.share(self.augment(batch, self.generator)))
                self.scheduler.step()
                if self.average is not None:
                    self.average.update(self.model)
                progress.loss_total += loss.item() * len(batch)
                progress.windows += len(batch)
                progress.next_batch = index + 1
                if index % 50 == 0:
                    bar.set_postfix({self.loss_label: f"{progress.loss_total / progress.windows:.4g}"})
                if self.replica.any(stop_requested()):
                    return True
        return False

    def loop(self) -> None:
        """The epochs left, until the end, the budget or a stop signal."""
        args = self.args
        budget_s = args.max_minutes * 60 if args.max_minutes else math.inf
        print(f"{len(self.windows)} training windows of {self.config.sequence_frames} frames, "
              f"{sum(p.numel() for p in self.model.parameters())} parameters, device {self.device}, "
              f"precision {self.precision}, compile {'on' if args.compile else 'off'}, "
              f"{self.replica.world} x {self.threads} threads")
        progress = self.progress
        with stop_requests() if self.replica.leader else nullcontext([]) as received:
            def stop_requested() -> bool:
                return bool(received) or time.monotonic() - self.started > budget_s

            for epoch in range(self.first_epoch, args.epochs + 1):
                if progress is None or progress.epoch != epoch:
                    progress = EpochProgress.shuffled(epoch, len(self.windows), self.generator, self.device)
                stopping = self.train_epoch(progress, stop_requested)
                rng_ranks = self.replica.gather(torch.get_rng_state())
                if self.replica.leader:  # the followers wait in the vote below while the leader validates and saves
                    self.validate_and_save(progress, rng_ranks)
                if self.replica.any(stopping or bool(received)):
                    if self.replica.leader:
                        why = signal.Signals(received[0]).name if received else f"the {args.max_minutes}-minute budget"
                        print(f"stopped after {why}; resume with --resume")
                    return


def train(args: argparse.Namespace, replica: Replica = Replica()) -> Path:
    """One process's part of a run; returns the path of the best checkpoint."""
    run = Run(args, replica)
    run.loop()
    return run.best_path


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    try:
        processes = resolve_processes(args.processes, args.threads, "cuda" if torch.cuda.is_available() else "cpu")
    except ValueError as error:
        raise SystemExit(f"--processes: {error}") from None
    if args.batch_size % processes:
        raise SystemExit(f"--processes {processes} must divide --batch-size {args.batch_size}")
    run_replicated(train, processes, args)


if __name__ == "__main__":
    main()
