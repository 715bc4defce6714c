"""MPJPE (positions) or Euler MAE (angles) tables per action and protocol, for any predictor (PyTorch module or
ONNX session)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from model.data import DatasetSpec, Sequence
from model.data.sequences import Representation
from model.metrics import euler_mae_per_frame, horizon_frames, mpjpe_tables
from model.windows import INPUT_FRAMES, protocol_windows

Predictor = Callable[[np.ndarray], np.ndarray]  # (batch, observed, J*3) mm -> (batch, horizon, J*3) mm


def zero_velocity(observed: np.ndarray, horizon: int) -> np.ndarray:
    """The baseline every table carries: the last observed pose, held."""
    return np.repeat(observed[:, -1:], horizon, axis=1)


Scores = Callable[[np.ndarray, np.ndarray], dict[str, np.ndarray]]  # predicted, true future -> per-frame metrics


def scorer(spec: DatasetSpec, representation: Representation) -> tuple[list[int] | slice, Scores]:
    """The nodes a predictor sees and how its future is scored: MPJPE over the used joints and the full tree
    ("used", "full", mm) for positions; Euler MAE ("mae", rad) over every rotation for exp-map angles."""
    if representation == "positions":
        skeleton = spec.skeleton
        return list(skeleton.used_joints), lambda predicted, future: mpjpe_tables(predicted, future, skeleton)
    return slice(None), lambda predicted, future: {"mae": euler_mae_per_frame(
        predicted.reshape(*predicted.shape[:2], -1), future.reshape(*future.shape[:2], -1))}


def evaluate(predict: Predictor, spec: DatasetSpec, sequences: list[Sequence], horizon: int,
             protocols: tuple[str, ...] | None = None, observed_frames: int = INPUT_FRAMES,
             representation: Representation = "positions") -> dict:
    """{protocol: {action: {"model"|"zero_velocity": {"full"|"used"|"mae": {ms: value}}, "windows": n}}}.

    Actions whose files are missing get {"missing": True}; an "average" entry averages the others.
    A predictor that observes more than 10 frames gets windows that start earlier by the difference,
    so every predictor is scored on the same future frames. Protocols default to the dataset's test ones.
    """
    nodes, score = scorer(spec, representation)
    frames_at = horizon_frames(horizon)
    results: dict = {}
    for protocol in protocols or spec.test_protocols:
        table: dict = {}
        for action in spec.actions:
            windows = protocol_windows(sequences, action, protocol, INPUT_FRAMES + horizon,
                                       lead=observed_frames - INPUT_FRAMES)
            if len(windows) == 0:
                table[action] = {"missing": True}
                continue
            observed = windows[:, :observed_frames, nodes].reshape(len(windows), observed_frames, -1)
            future = windows[:, observed_frames:].astype(np.float64)
            entry: dict = {"windows": len(windows)}
            candidates = {"model": lambda: predict(observed), "zero_velocity": lambda: zero_velocity(observed, horizon)}
            for name, run in candidates.items():
                predicted = np.asarray(run(), dtype=np.float64).reshape(len(windows), horizon, -1, 3)
                per_frame = score(predicted, future)
                entry[name] = {k: {ms: float(v[i]) for ms, i in frames_at.items()} for k, v in per_frame.items()}
            table[action] = entry
        present = [e for e in table.values() if not e.get("missing")]
        if present:
            table["average"] = {
                name: {k: {ms: float(np.mean([e[name][k][ms] for e in present])) for ms in frames_at}
                       for k in present[0][name]}
                for name in ("model", "zero_velocity")
            }
        results[protocol] = table
    return results
