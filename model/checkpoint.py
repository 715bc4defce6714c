"""Reading training checkpoints, and running a network as a numpy predictor (evaluation, export, training)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch

from model.mgcn import MGCN
from model.presets import MGCNConfig, make_config


def read_checkpoint(path: Path) -> tuple[MGCNConfig, dict]:
    """A checkpoint's network config and its whole saved state (weights, and for last.pt what resuming needs)."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    return make_config("paper", **state["config"]), state


def load_checkpoint(path: Path) -> tuple[MGCN, dict]:
    """The network of a checkpoint in eval mode (the weights it was selected with), and its saved state."""
    config, state = read_checkpoint(path)
    network = MGCN(config)
    network.load_state_dict(state["model"])
    return network.eval(), state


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
