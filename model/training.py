"""One optimisation step and the recipe around it: loss, augmentation, numeric precision, compilation.

`mgcn-train` and `bench/train_step.py` build their steps here, so the benchmark times exactly what
training runs.
"""

from __future__ import annotations

import copy
import platform
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from model.mirror import Mirror
from model.skeleton import Skeleton

Precision = Literal["fp32", "bf16"]
PRECISION_CHOICES = ("auto", "fp32", "bf16")


@dataclass(frozen=True)
class Recipe:
    """The training changes compared in docs/experiments.md (the short-budget recipe protocol); the defaults are
    the paper's recipe."""

    velocity_weight: float = 0.0  # weight of the MPJPE of frame-to-frame velocities, added to the loss
    reverse_probability: float = 0.0  # a window played backwards is also a plausible motion
    mirror_probability: float = 0.0  # left/right swapped, x negated
    clip: float = 1.0  # gradient norm clip
    teacher_weight: float = 0.0  # weight of the loss against a teacher's forecast of the future frames
    observed_weight: float = 1.0  # weight of each observed frame's reconstruction against 1 for a future frame


Teacher = Callable[[torch.Tensor], torch.Tensor]  # observed frames -> forecast future frames, no gradient
# (parameters, this process's loss) -> the mean loss, each gradient replaced by its mean over data-parallel processes
GradientAverage = Callable[[list[torch.Tensor], torch.Tensor], torch.Tensor]


def cpu_flags() -> set[str]:
    """The CPU's feature flags (Linux /proc/cpuinfo); empty where they cannot be read."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((row for row in text.splitlines() if row.startswith("flags")), "")
    return set(line.partition(":")[2].split())


def bf16_unit(flags: set[str] | None = None) -> str | None:
    """Which bf16 matrix unit the CPU has: "amx" (AMX-BF16), "avx512_bf16", or None (bf16 would be emulated)."""
    flags = cpu_flags() if flags is None else flags
    if "amx_bf16" in flags:
        return "amx"
    if "avx512_bf16" in flags:
        return "avx512_bf16"
    return None


def resolve_precision(choice: str, device: torch.device, flags: set[str] | None = None) -> Precision:
    """`auto`: bf16 autocast where the hardware runs bf16 matmuls natively (CUDA, or a CPU with a bf16
    unit), else float32. Measured with bench/train_step.py; the DCT and IDCT stay float32 either way."""
    if choice not in PRECISION_CHOICES:
        raise ValueError(f"precision must be one of {PRECISION_CHOICES}, got {choice!r}")
    if choice != "auto":
        return choice  # type: ignore[return-value]
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if bf16_unit(flags) is not None and platform.machine() in ("x86_64", "AMD64") else "fp32"


def _frame_mean(errors: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    """The mean of (batch, frames, ...) errors, each frame counted with its weight (None: all alike)."""
    if weights is None:
        return errors.mean()
    per_frame = errors.flatten(2).mean(dim=(0, 2))
    return (per_frame * weights).sum() / weights.sum()


def _joint_distances(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (predicted - target).unflatten(-1, (-1, 3)).norm(dim=-1)


def _absolute_errors(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return (predicted - target).abs()


def mpjpe(predicted: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """Mean per-joint position error over every frame and joint, in the inputs' units."""
    return _frame_mean(_joint_distances(predicted, target), weights)


def _with_velocity(errors: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], predicted: torch.Tensor,
                   target: torch.Tensor, velocity_weight: float, weights: torch.Tensor | None) -> torch.Tensor:
    """The frame-weighted mean error, plus `velocity_weight` times that of the frame-to-frame differences (a
    difference counts with the weight of the frame it arrives at)."""
    predicted = predicted.float()
    loss = _frame_mean(errors(predicted, target), weights)
    if velocity_weight:
        later = None if weights is None else weights[1:]
        loss = loss + velocity_weight * _frame_mean(errors(predicted.diff(dim=1), target.diff(dim=1)), later)
    return loss


def motion_loss(predicted: torch.Tensor, target: torch.Tensor, velocity_weight: float = 0.0,
                weights: torch.Tensor | None = None) -> torch.Tensor:
    """The paper's MPJPE over all frames, plus optionally the MPJPE of the frame-to-frame velocities."""
    return _with_velocity(_joint_distances, predicted, target, velocity_weight, weights)


def angle_loss(predicted: torch.Tensor, target: torch.Tensor, velocity_weight: float = 0.0,
               weights: torch.Tensor | None = None) -> torch.Tensor:
    """The paper's Eq. 10 for angles: the mean absolute error over every frame and dimension (radians), plus
    optionally that of the frame-to-frame differences."""
    return _with_velocity(_absolute_errors, predicted, target, velocity_weight, weights)


def frame_weights(observed: int, future: int, observed_weight: float,
                  device: torch.device | str = "cpu") -> torch.Tensor | None:
    """Per-frame loss weights: `observed_weight` for each reconstructed observed frame, 1 for each future one.
    None (a plain mean) at weight 1, the paper's loss over all frames."""
    if observed_weight == 1.0:
        return None
    return torch.tensor([observed_weight] * observed + [1.0] * future, device=device)


LOSSES = {"positions": motion_loss, "expmap": angle_loss}


class Augmenter:
    """Random time reversal and left/right mirroring of (batch, frames, J*3) windows."""

    def __init__(self, skeleton: Skeleton, recipe: Recipe, device: torch.device | str = "cpu") -> None:
        self.recipe = recipe
        self.mirror = Mirror(skeleton).to(device)

    @property
    def active(self) -> bool:
        return bool(self.recipe.reverse_probability or self.recipe.mirror_probability)

    def __call__(self, windows: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        if not self.active:
            return windows
        batch = len(windows)
        reverse = (torch.rand(batch, generator=generator) < self.recipe.reverse_probability).to(windows.device)
        mirror = (torch.rand(batch, generator=generator) < self.recipe.mirror_probability).to(windows.device)
        windows = torch.where(reverse[:, None, None], windows.flip(1), windows)
        if not self.recipe.mirror_probability:  # angles are never mirrored (positions only)
            return windows
        return torch.where(mirror[:, None, None], self.mirror(windows), windows)


def make_train_step(model: nn.Module, optimizer: torch.optim.Optimizer, recipe: Recipe,
                    precision: Precision = "fp32", compile: bool = False,
                    teacher: Teacher | None = None,
                    average_gradients: GradientAverage | None = None) -> Callable[[torch.Tensor], torch.Tensor]:
    """windows (batch, input_frames + horizon, J*3) mm -> the loss after one clipped optimiser step.

    With a teacher (distillation), the loss adds `recipe.teacher_weight` times the same loss between the
    predicted future and the teacher's forecast from the same observed frames. With `average_gradients`
    (data-parallel training, model.parallel), the gradients are averaged over the processes before the clip.
    """
    observed_frames = model.config.input_frames
    device_type = next(model.parameters()).device.type
    loss = LOSSES[model.config.representation]
    weights = frame_weights(observed_frames, model.config.horizon, recipe.observed_weight, device_type)
    if (teacher is None) != (recipe.teacher_weight == 0):
        raise ValueError("a teacher needs a teacher_weight, and a teacher_weight a teacher")

    def loss_of(windows: torch.Tensor, taught: torch.Tensor | None) -> torch.Tensor:
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            predicted = model.forward_sequence(windows[:, :observed_frames])
        total = loss(predicted, windows, recipe.velocity_weight, weights)
        if taught is not None:
            total = total + recipe.teacher_weight * loss(predicted[:, observed_frames:], taught, recipe.velocity_weight)
        return total

    forward = torch.compile(loss_of, dynamic=False) if compile else loss_of
    parameters = [p for p in model.parameters() if p.requires_grad]

    def step(windows: torch.Tensor) -> torch.Tensor:
        taught = None
        if teacher is not None:
            with torch.no_grad():
                taught = teacher(windows[:, :observed_frames])
        loss = forward(windows, taught)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if average_gradients is not None:
            loss = average_gradients(parameters, loss)
        torch.nn.utils.clip_grad_norm_(parameters, recipe.clip, foreach=True)
        optimizer.step()
        return loss.detach()

    return step


class WeightAverage:
    """An exponential moving average of a model's parameters and batch-norm statistics, for evaluation.

    The decay warms up as min(decay, (1 + n) / (10 + n)) after n updates, so the average forgets the
    initial weights and, above all, batch norm's initial running variance of 1 (the true one here is
    about 1e-3: a plain EMA of it would shrink every normalised feature for thousands of steps).
    """

    def __init__(self, model: nn.Module, decay: float, updates: int = 0) -> None:
        self.module = copy.deepcopy(model).eval()
        self.decay, self.updates = decay, updates
        for parameter in self.module.parameters():
            parameter.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        decay = min(self.decay, (1 + self.updates) / (10 + self.updates))
        averaged = [t for t in self.module.state_dict().values() if t.is_floating_point()]
        live = [t for t in model.state_dict().values() if t.is_floating_point()]
        torch._foreach_lerp_(averaged, live, 1.0 - decay)
        for target, source in zip(self.module.buffers(), model.buffers()):
            if not source.is_floating_point():
                target.copy_(source)


def make_optimizer(model: nn.Module, lr: float, weight_decay: float = 0.0) -> torch.optim.Optimizer:
    """Adam, the paper's optimiser, fused into one kernel where torch has it (CPU, CUDA): the foreach form was
    several times slower on `small`'s many small tensors, for the same update up to float rounding.

    With `weight_decay`, AdamW's decoupled decay (siMLPe's recipe has weight decay) shrinks every parameter of
    two or more dimensions (weights, adjacencies, the STM maps, and the STM maps' column biases, which are
    stored as matrices) and leaves the vectors alone: batch norm's scales and shifts and the other biases, whose
    decay would only pull the normalisation towards zero."""
    fused = next(model.parameters()).device.type in ("cpu", "cuda")
    options = {"lr": lr, "fused": fused, "foreach": None if fused else True}
    if weight_decay == 0.0:
        return torch.optim.Adam(model.parameters(), **options)
    matrices = [p for p in model.parameters() if p.ndim >= 2]
    vectors = [p for p in model.parameters() if p.ndim < 2]
    return torch.optim.AdamW([{"params": matrices, "weight_decay": weight_decay},
                              {"params": vectors, "weight_decay": 0.0}], **options)
