"""MPJPE (positions) or Euler MAE (angles) tables per action and protocol, for any predictor (PyTorch module or
ONNX session)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from model.data import DatasetSpec, Sequence
from model.data.sequences import Representation
from model.kinematics import forward_kinematics
from model.metrics import euler_differences, horizon_frames, mae_of_differences, mpjpe_per_frame, mpjpe_tables
from model.skeleton import get_angle_nodes
from model.windows import INPUT_FRAMES, protocol_windows

Predictor = Callable[[np.ndarray], np.ndarray]  # (batch, observed, J*3) mm -> (batch, horizon, J*3) mm


def zero_velocity(observed: np.ndarray, horizon: int) -> np.ndarray:
    """The baseline every table carries: the last observed pose, held."""
    return np.repeat(observed[:, -1:], horizon, axis=1)


@dataclass(frozen=True)
class Scorer:
    """What a predictor sees of a window (its nodes) and how its future is scored: MPJPE over the used joints
    and the full tree ("used", "full", mm) for positions; for exp-map angles, the literature's Euler MAE ("mae",
    rad), the same with each angle difference wrapped onto the circle ("mae_wrapped", rad) and the 32-joint
    MPJPE through forward kinematics ("fk", mm), the dims a model does not predict held at their last observed
    value."""

    observe: Callable[[np.ndarray, int], np.ndarray]  # windows, observed frames -> (n, frames, nodes)
    score: Callable[[np.ndarray, np.ndarray, int], dict[str, np.ndarray]]  # predicted, windows, observed -> metrics


def scorer(spec: DatasetSpec, representation: Representation) -> Scorer:
    skeleton = spec.skeleton
    if representation == "positions":
        used = list(skeleton.used_joints)

        def score_positions(predicted: np.ndarray, windows: np.ndarray, observed: int) -> dict[str, np.ndarray]:
            return mpjpe_tables(predicted.reshape(len(windows), -1, len(used), 3),
                                windows[:, observed:].astype(np.float64), skeleton)
        return Scorer(lambda windows, k: windows[:, :k, used].reshape(len(windows), k, -1), score_positions)
    dims = list(get_angle_nodes(skeleton.name).dims)

    def rows(windows: np.ndarray) -> np.ndarray:
        return windows.reshape(len(windows), windows.shape[1], -1).astype(np.float64)

    def score_angles(predicted: np.ndarray, windows: np.ndarray, observed: int) -> dict[str, np.ndarray]:
        truth = rows(windows)
        full = np.repeat(truth[:, observed - 1:observed], predicted.shape[1], axis=1)
        full[..., dims] = predicted.reshape(len(windows), predicted.shape[1], -1)
        future = truth[:, observed:]
        positions = [forward_kinematics(r.reshape(-1, r.shape[-1]), skeleton).reshape(*r.shape[:2], -1, 3)
                     for r in (full, future)]
        differences = euler_differences(full, future)  # the Euler conversion once, for both MAEs
        return {"mae": mae_of_differences(differences), "mae_wrapped": mae_of_differences(differences, wrap=True),
                "fk": mpjpe_per_frame(*positions)}
    return Scorer(lambda windows, k: rows(windows)[:, :k, dims], score_angles)


def evaluate(predict: Predictor, spec: DatasetSpec, sequences: list[Sequence], horizon: int,
             protocols: tuple[str, ...] | None = None, observed_frames: int = INPUT_FRAMES,
             representation: Representation = "positions") -> dict:
    """{protocol: {action: {"model"|"zero_velocity": {metric: {ms: value}}, "windows": n}}}.

    Actions whose files are missing get {"missing": True}; an "average" entry averages the others.
    A predictor that observes more than 10 frames gets windows that start earlier by the difference,
    so every predictor is scored on the same future frames. Protocols default to the dataset's test ones.
    """
    measure = scorer(spec, representation)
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
            observed = measure.observe(windows, observed_frames)
            entry: dict = {"windows": len(windows)}
            candidates = {"model": lambda observed=observed: predict(observed),
                          "zero_velocity": lambda observed=observed: zero_velocity(observed, horizon)}
            for name, run in candidates.items():
                predicted = np.asarray(run(), dtype=np.float64).reshape(len(windows), horizon, -1)
                per_frame = measure.score(predicted, windows, observed_frames)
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
