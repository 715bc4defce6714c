"""mgcn-info: parameter count and FLOPs per prediction of every preset."""

from __future__ import annotations

import argparse

import torch
from torch.utils.flop_counter import FlopCounterMode

from model.mgcn import MGCN
from model.presets import PRESETS, MGCNConfig, make_config
from model.skeleton import get_skeleton


def cost(preset: str, horizon: int, skeleton: str = "h36m") -> dict[str, float]:
    """Parameters and FLOPs (2 per multiply-add) of one batch-1 prediction, counted by PyTorch."""
    return network_cost(make_config(preset, horizon=horizon, skeleton=skeleton))


def network_cost(config: MGCNConfig) -> dict[str, float]:
    """cost() of any configuration, e.g. a model card's (which may override its preset's sizes)."""
    network = MGCN(config).eval()
    observed = torch.zeros(1, config.input_frames, 3 * get_skeleton(config.skeleton).num_used)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        network(observed)
    return {"parameters": sum(p.numel() for p in network.parameters()), "flops": counter.get_total_flops()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mgcn-info", description=__doc__)
    parser.add_argument("--skeleton", choices=["h36m", "cmu"], default="h36m")
    args = parser.parse_args(argv)
    print("| preset | horizon | parameters | MFLOP / prediction |\n|---|---|---|---|")
    for preset in PRESETS:
        for horizon in (10, 25):
            c = cost(preset, horizon, args.skeleton)
            print(f"| {preset} | {horizon} | {c['parameters'] / 1e6:.2f} M | {c['flops'] / 1e6:.1f} |")


if __name__ == "__main__":
    main()
