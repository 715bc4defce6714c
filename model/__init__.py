"""MGCN human motion prediction: skeletons, data, the network, training, evaluation, export (PyTorch)."""

from __future__ import annotations

from typing import Any


def build_model(preset: str = "paper", **overrides: Any):
    """The one public way to get a network: a preset's config with fields overridden (e.g. horizon=25)."""
    from model.mgcn import MGCN
    from model.presets import make_config

    return MGCN(make_config(preset, **overrides))


__all__ = ["build_model"]
