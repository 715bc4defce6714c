"""A root-path model (model/root_path.py): the future root translation and heading of world-frame answers."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnxruntime

from service.core.card import ModelCard, ModelLoadError
from service.core.frames import PoseFormat, absolute_path, from_model_frame, relative_path

CARD_FORMAT = "mgcn-root-path/1"


class RootPathModel:
    """Places a pose model's world-frame forecast: where the root goes and which way it turns, frame by frame."""

    def __init__(self, path: Path, session: onnxruntime.InferenceSession, card: dict) -> None:
        try:
            if card.get("format") != CARD_FORMAT:
                raise ValueError(f"card format {card.get('format')!r}, expected {CARD_FORMAT!r}")
            self.name, self.skeleton = str(card["name"]), str(card["skeleton"])
            self.nodes, self.input_frames = 3 * int(card["joints"]), int(card["input_frames"])
            self.horizon = int(card["horizon"])
        except (KeyError, TypeError, ValueError) as error:
            raise ModelLoadError(f"{path}: invalid root-path card: {error}") from None
        if ([i.name for i in session.get_inputs()] != ["poses", "path"]
                or [o.name for o in session.get_outputs()] != ["future_path"]):
            raise ModelLoadError(f"{path}: expected inputs 'poses' and 'path' and output 'future_path'")
        self.path, self.session, self.card = path, session, card
        future = self.session.run(None, {"poses": np.zeros((2, self.input_frames, self.nodes), np.float32),
                                         "path": np.zeros((2, self.input_frames, 4), np.float32)})[0]
        if future.shape != (2, self.horizon, 4) or not np.isfinite(future).all():
            raise ModelLoadError(f"{path}: warm-up gave output of shape {future.shape}, expected (2, "
                                 f"{self.horizon}, 4) and finite")

    def world_paths(self, windows: np.ndarray, motions: np.ndarray, frames: int) -> np.ndarray:
        """(n, input_frames, nodes) model-frame windows and (n, input_frames, 4) their world root motion ->
        (n, frames, 4) the future root xyz and heading in the world."""
        if frames > self.horizon:
            raise ValueError(f"{self.name} predicts {self.horizon} frames of root path, not {frames}")
        observed = relative_path(motions, motions.shape[1] - 1).astype(np.float32)
        future = self.session.run(None, {"poses": windows.astype(np.float32, copy=False), "path": observed})[0]
        return absolute_path(future[:, :frames].astype(np.float64), motions[:, -1])


def client_answers(future: np.ndarray, windows: np.ndarray, motions: Sequence[np.ndarray | None], fmt: PoseFormat,
                   card: ModelCard, root_path: RootPathModel | None = None) -> list[np.ndarray]:
    """(n, T, joints*3) model-frame forecasts of these windows -> n answers in the client's format. In the world
    frame the root goes where `root_path` says (one call for all windows), or on at constant velocity where
    there is none, it covers fewer than T frames or a window's motion history is shorter than it reads."""
    frames = future.shape[1]
    paths: list[np.ndarray | None] = [None] * len(future)
    known = [m for m in motions if m is not None]
    if (fmt.frame == "world" and root_path is not None and frames <= root_path.horizon
            and len(known) == len(motions) and all(len(m) >= root_path.input_frames for m in known)):
        observed = np.stack([m[-root_path.input_frames:] for m in known])
        paths = list(root_path.world_paths(windows, observed, frames))
    return [from_model_frame(f, fmt, card, m, path) for f, m, path in zip(future, motions, paths)]
