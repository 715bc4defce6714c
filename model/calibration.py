"""Split conformal radii for predicted joints: how far each joint may be off, at a chosen coverage.

A score is a joint's error norm divided by a scale computed from the observed window (locally adaptive
conformal prediction), per future frame and joint; its finite-sample-corrected quantiles on held-out windows
give radius = quantile x scale for a new window, covering the true position with at least that probability
when windows are exchangeable.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from model.windows import INPUT_FRAMES
from service.core.root_path import RootPathModel, client_answers
from service.core.uncertainty import joint_speed, model_frame_scale, world_frame_scale

COVERAGES = (0.5, 0.8, 0.9, 0.95, 0.99)
SPEED_STEPS = 5  # the scale: a joint's mean speed over its last 5 observed steps ...
FLOOR_MM = 4.0  # ... plus 4 mm a frame ...
STRENGTHS = (0.0, 0.25, 0.5, 0.75, 1.0)  # ... to a power chosen per future frame (0: fixed radii)
FIT_COVERAGE = 0.9  # the level whose mean radius picks each frame's strength
CALIBRATION_STRIDE = 5  # a window every 5 frames of every validation recording
FULL_LAYOUT = {"h36m": "h36m32", "cmu": "cmu38"}  # the full-tree layout of each skeleton (service.core.frames)
Scale = Callable[[np.ndarray], np.ndarray]  # observed (windows, frames, joints, 3) mm -> (windows, joints) mm


def conformal_quantile(scores: np.ndarray, coverage: float) -> np.ndarray:
    """The ceil((n + 1) coverage)-th smallest of n scores along axis 0 (inf where that exceeds n): the split
    conformal quantile, whose radius covers a new exchangeable score with probability >= coverage."""
    n = scores.shape[0]
    rank = math.ceil((n + 1) * coverage)
    if rank > n:
        return np.full(scores.shape[1:], np.inf)
    return np.partition(scores, rank - 1, axis=0)[rank - 1]


def _speed(observed: np.ndarray, frames: int) -> np.ndarray:
    """Mean joint speed over the last `frames` observed steps, mm a frame: (windows, joints)."""
    return joint_speed(observed.reshape(*observed.shape[:2], -1), frames)


def make_scale(kind: str, floor_mm: float) -> Scale:
    """The scales tried (docs/uncertainty.md): 'fixed' (1: plain split conformal), 'speed2' (the last step),
    'speed5' and 'speed9' (mean speed over the last 5 or all 9 steps), each plus a floor in mm a frame;
    'sqrt5' (the square root of speed5 plus the floor) and 'body5' (the mean speed of every joint of the
    window, the whole body's motion, plus the floor)."""
    if kind == "fixed":
        return lambda observed: np.ones(observed.shape[:1] + observed.shape[2:3])
    if kind == "sqrt5":
        return lambda observed: np.sqrt(_speed(observed, 5) + floor_mm)
    if kind == "body5":
        return lambda observed: np.repeat(_speed(observed, 5).mean(axis=1, keepdims=True) + floor_mm,
                                          observed.shape[2], axis=1)
    frames = {"speed2": 1, "speed5": 5, "speed9": 9}[kind]
    return lambda observed: _speed(observed, frames) + floor_mm


def joint_errors(predicted: np.ndarray, future: np.ndarray) -> np.ndarray:
    """(windows, frames, joints, 3) pair -> (windows, frames, joints) error norms, mm."""
    return np.linalg.norm(predicted - future, axis=-1)


def calibrate(errors: np.ndarray, scales: np.ndarray, coverages: tuple[float, ...] = COVERAGES) -> np.ndarray:
    """(windows, frames, joints) errors and (windows, joints) scales -> (levels, frames, joints) score quantiles."""
    scores = errors / scales[:, None, :]
    return np.stack([conformal_quantile(scores, c) for c in coverages])


def coverage_and_width(errors: np.ndarray, scales: np.ndarray, quantiles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """On windows the calibration never saw: (levels, frames) fraction of joints inside their radius, and
    (levels, frames) mean radius in mm (sharpness)."""
    radii = quantiles[:, None] * scales[None, :, None, :]  # (levels, windows, frames, joints)
    inside = errors[None] <= radii
    return inside.mean(axis=(1, 3)), radii.mean(axis=(1, 3))


def speed_scale(observed: np.ndarray) -> np.ndarray:
    """(windows, frames, joints, 3) mm -> (windows, joints): the service's model-frame scale."""
    return model_frame_scale(observed.reshape(*observed.shape[:2], -1), SPEED_STEPS, FLOOR_MM)


def fit_width(scores: np.ndarray, scale: np.ndarray) -> float:
    """(windows, joints) scores of one future frame (its errors over `scale`) -> the mean radius at FIT_COVERAGE:
    what a strength is judged by."""
    return float((conformal_quantile(scores, FIT_COVERAGE) * scale).mean())


def fit_strengths(errors: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """(frames,) the power of the speed scale that gives each future frame its smallest mean radius at
    FIT_COVERAGE: near 0.5 short-term, where speed says much about the error, and towards 0 far ahead."""
    chosen, scales = [], [speed ** strength for strength in STRENGTHS]  # the same for every frame
    for frame in range(errors.shape[1]):
        widths = [fit_width(errors[:, frame] / scale, scale) for scale in scales]
        chosen.append(STRENGTHS[int(np.argmin(widths))])
    return np.array(chosen)


def adaptive_quantiles(errors: np.ndarray, speed: np.ndarray, strengths: np.ndarray,
                       coverages: tuple[float, ...] = COVERAGES) -> np.ndarray:
    """(levels, frames, joints) quantiles of error / speed ** strength[frame]."""
    scores = errors / speed[:, None, :] ** strengths[None, :, None]
    return np.stack([conformal_quantile(scores, c) for c in coverages])


def windows_of(sequences: list, horizon: int, stride: int, used: list[int] | slice) -> dict[int, np.ndarray]:
    """{sub-action: (windows, 10 + horizon, joints, 3)} over every recording, a window every `stride` frames."""
    length = INPUT_FRAMES + horizon
    by_subaction: dict[int, list[np.ndarray]] = {}
    for sequence in sequences:
        frames = sequence.frames[:, used]
        starts = range(0, len(frames) - length + 1, stride)
        by_subaction.setdefault(sequence.subaction, []).extend(frames[s:s + length] for s in starts)
    return {sub: np.stack(w) for sub, w in by_subaction.items()}


def errors_and_observed(predict, windows: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(errors (windows, horizon, joints) mm, observed (windows, 10, joints, 3)) of a predictor on windows."""
    observed = windows[:, :INPUT_FRAMES]
    flat = observed.reshape(len(windows), INPUT_FRAMES, -1).astype(np.float32)
    predicted = np.concatenate([predict(flat[i:i + 512]) for i in range(0, len(flat), 512)])
    predicted = predicted.reshape(len(windows), horizon, -1, 3)
    return joint_errors(predicted, windows[:, INPUT_FRAMES:]), observed


def calibration_card(errors: np.ndarray, observed: np.ndarray, calibrated_on: str,
                     strengths: np.ndarray | None = None) -> dict:
    """What the service needs to compute radii with numpy, and how they were made (the model card's entry);
    the scale's strength per frame fitted (fit_strengths) unless given."""
    speed = speed_scale(observed)
    strengths = fit_strengths(errors, speed) if strengths is None else np.asarray(strengths, dtype=float)
    quantiles = adaptive_quantiles(errors, speed, strengths)
    return {
        "method": "split conformal prediction, locally adaptive, finite-sample corrected",
        "definition": f"radius[frame][joint] = quantile[level][frame][joint] * (mean speed of the joint over its "
                      f"last {SPEED_STEPS} observed steps, mm a frame, + {FLOOR_MM:g}) ** strength[frame]; "
                      "levels between the calibrated ones are interpolated linearly",
        "speed_steps": SPEED_STEPS, "floor_mm": FLOOR_MM, "strengths": strengths.tolist(),
        "coverages": list(COVERAGES), "quantiles": np.round(quantiles, 4).tolist(),
        "frame": "model (root-relative)", "calibrated_on": calibrated_on, "windows": len(errors),
    }


Part = tuple[Callable[[np.ndarray], np.ndarray], list]  # a predictor and sequences it never trained on


def calibrate_predictors(parts: list[Part], spec, horizon: int, stride: int = CALIBRATION_STRIDE,
                         described: str | None = None) -> dict:
    """The card's calibration entry from every part's windows pooled: each part a predictor and sequences
    it never trained on (the model on its validation split; models of its recipe on the subjects it trained on,
    each left out of one of them), so the radii hold for people the scores came from and, as they are
    exchangeable, for a new one."""
    used = list(spec.skeleton.used_joints)
    measured = [errors_and_observed(predict, np.concatenate(list(windows_of(sequences, horizon, stride, used)
                                                                 .values())), horizon)
                for predict, sequences in parts]
    folders = ",".join(sorted({s.folder for _, sequences in parts for s in sequences}))
    held_out = " (held-out files)" if "val" in spec.holdout_from.values() else ""
    calibrated_on = described or f"{spec.name} {folders}{held_out}, a window every {stride} frames"
    return calibration_card(np.concatenate([e for e, _ in measured]), np.concatenate([o for _, o in measured]),
                            calibrated_on)


def calibrate_predictor(predict: Callable[[np.ndarray], np.ndarray], spec, sequences: list, horizon: int,
                        stride: int = CALIBRATION_STRIDE) -> dict:
    """The card's calibration entry for a predictor, from windows of the validation sequences."""
    return calibrate_predictors([(predict, sequences)], spec, horizon, stride)


def world_errors_and_scales(predict: Callable[[np.ndarray], np.ndarray], card: dict, world_sequences: list,
                            horizon: int, stride: int = CALIBRATION_STRIDE, root_path: RootPathModel | None = None
                            ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{sub-action: (errors (windows, horizon, full tree), scales (windows, full tree))} of the service's own
    world transform (service.core.frames) around the model, against the recorded world positions, the root's
    path included: `root_path`'s forecast, or constant velocity without one."""
    from service.core.card import ModelCard
    from service.core.frames import PoseFormat, to_model_frame

    service_card = ModelCard.from_dict(card, Path("calibration"))
    fmt = PoseFormat(layout=FULL_LAYOUT[card["skeleton"]["name"]], frame="world")
    measured = {}
    for subaction, windows in windows_of(world_sequences, horizon, stride, slice(None)).items():
        rows, motions = zip(*(to_model_frame(w[:INPUT_FRAMES], fmt, service_card) for w in windows))
        rows, motions = np.stack(rows), np.stack(motions)
        future = np.concatenate([predict(rows[i:i + 512]) for i in range(0, len(rows), 512)])
        predicted = np.stack(client_answers(future, rows, motions, fmt, service_card, root_path))
        errors = joint_errors(predicted.astype(np.float64), windows[:, INPUT_FRAMES:].astype(np.float64))
        scale = world_frame_scale(rows, motions, SPEED_STEPS, FLOOR_MM, list(service_card.used_joints),
                                  service_card.full_tree_joints)
        measured[subaction] = (errors, scale)
    return measured


def calibrate_world(parts: list[Part], card: dict, horizon: int, stride: int = CALIBRATION_STRIDE,
                    root_path: RootPathModel | None = None) -> dict:
    """The card's world-frame entry: full-tree radii in the world frame, the root's path included (`root_path`'s,
    else constant velocity), from every part's world-frame sequences pooled (as calibrate_predictors)."""
    measured = [m for predict, world in parts for m in world_errors_and_scales(predict, card, world, horizon,
                                                                               stride, root_path).values()]
    errors = np.concatenate([e for e, _ in measured])
    scale = np.concatenate([s for _, s in measured])
    strengths = fit_strengths(errors, scale)
    quantiles = adaptive_quantiles(errors, scale, strengths)
    return {
        "definition": f"radius[frame][full-tree joint] = quantile[level][frame][joint] * (the joint's model-frame "
                      f"mean speed over its last {SPEED_STEPS} observed steps, 0 for joints fixed in the model "
                      f"frame, + the root's last step, mm, + {FLOOR_MM:g}) ** strength[frame]",
        "strengths": strengths.tolist(), "coverages": list(COVERAGES), "quantiles": np.round(quantiles, 4).tolist(),
        "windows": len(errors), "root_path": "constant velocity" if root_path is None else (
            f"{root_path.name} (trained on {' '.join(root_path.card['training']['folders'])})"),
    }
