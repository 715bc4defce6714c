"""siMLPe retrained here on this project's training data, from as many observed frames as asked: the exact
comparison for the service's 10-frame window, which the published checkpoint (50 frames) cannot give.

    python bench/simlpe_retrained.py --observed 50     # its published setting: checks this reimplementation
    python bench/simlpe_retrained.py --observed 10     # the frames our models see
    python bench/simlpe_retrained.py --observed 50 --checkpoint checkpoints/simlpe-observed50/last.pt  # resumable
    python bench/simlpe_retrained.py score --checkpoint checkpoints/simlpe-observed50/last.pt  # a run so far
    python bench/simlpe_retrained.py table

The network is the peer's (siMLPe, Guo et al., WACV 2023, as in `../shared/peers/simlpe/simlpe_step.onnx`; a
test loads that graph's weights into it and gets its forecasts): the observed poses' DCT over time, a spatial
fully connected layer, 48 blocks of (temporal fully connected layer, layer norm over the coordinates) each added
to its input, a spatial layer out, the inverse DCT, its first 10 frames added to the last observed pose. The
authors' code adds one more residual around the 48 blocks; the published graph has none, and this follows the
graph. Trained as the authors' recipe says: 10 future frames, position and velocity L2 in metres, Adam 3e-4 (1e-5
for the last quarter of the steps) with weight decay 1e-4, batch 256, time reversal with probability 0.5,
40,000 steps, every window of one 25 fps sampling of Human3.6M S1 S6 S7 S8 S9. It is scored on S11 as our models
are (srnn8 and 256, 32-joint, mm), 25 frames by feeding its forecast back (three steps), as its authors do.
Rows go to bench/results/simlpe_retrained.jsonl.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.records import append_row, read_rows  # noqa: E402
from model.batches import TrainingWindows  # noqa: E402
from model.checkpoint import save_atomically  # noqa: E402
from model.data import default_data_root, get_dataset, load_split  # noqa: E402
from model.dct import dct_matrix  # noqa: E402
from model.evaluation import evaluate, scorer  # noqa: E402
from model.metrics import HORIZONS_MS  # noqa: E402
from model.training import Augmenter, Recipe, motion_loss  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "simlpe_retrained.jsonl"
STEP = 10  # future frames a forward pass forecasts
MM_PER_M = 1000.0
CHECKPOINT_EVERY = 1000  # steps between saves of a resumable run's state


class SiMLPe(nn.Module):
    """(batch, observed, nodes) metres -> (batch, 10, nodes) metres."""

    def __init__(self, observed: int, nodes: int, blocks: int = 48) -> None:
        super().__init__()
        if observed < STEP:
            raise ValueError(f"siMLPe forecasts the first {STEP} of its observed frames' length; got {observed}")
        self.register_buffer("dct", torch.tensor(dct_matrix(observed), dtype=torch.float32))
        self.spatial_in, self.spatial_out = nn.Linear(nodes, nodes), nn.Linear(nodes, nodes)
        self.temporal = nn.ModuleList(nn.Linear(observed, observed) for _ in range(blocks))
        self.norms = nn.ModuleList(nn.LayerNorm(nodes) for _ in range(blocks))
        for layer in (*self.temporal, self.spatial_out):  # every block starts as the identity, the net at zero velocity
            nn.init.xavier_uniform_(layer.weight, gain=1e-8)
            nn.init.zeros_(layer.bias)

    def forward(self, poses: torch.Tensor) -> torch.Tensor:
        batch, frames, nodes = poses.shape

        def over_time(matrix: torch.Tensor, x: torch.Tensor) -> torch.Tensor:  # x: (frames, batch, nodes)
            return (matrix @ x.reshape(frames, -1)).view(frames, batch, nodes)  # one matrix product for the batch
        x = self.spatial_in(over_time(self.dct, poses.transpose(0, 1)))  # (coefficients, batch, nodes)
        for temporal, norm in zip(self.temporal, self.norms):
            x = x + norm(over_time(temporal.weight, x) + temporal.bias[:, None, None])
        return over_time(self.dct.T, self.spatial_out(x)).transpose(0, 1)[:, :STEP] + poses[:, -1:]


def from_published_graph(path: Path) -> SiMLPe:
    """The network with the weights of the peer's exported step graph (`simlpe_step.onnx`): the test that this
    reimplementation is siMLPe's network, layer for layer, is that it then forecasts what that graph does."""
    import onnx
    from onnx import numpy_helper

    weights = {w.name: torch.from_numpy(numpy_helper.to_array(w).copy()) for w in onnx.load(str(path)).graph.initializer}
    network = SiMLPe(weights["D"].shape[0], weights["WinT"].shape[0], blocks=sum(k.startswith("g") for k in weights))
    loaded = {"spatial_in.weight": weights["WinT"].T, "spatial_in.bias": weights["bin"],
              "spatial_out.weight": weights["WoutT"].T, "spatial_out.bias": weights["bout"], "dct": weights["D"]}
    for i in range(len(network.temporal)):
        loaded |= {f"temporal.{i}.weight": weights[f"W{i}"], f"temporal.{i}.bias": weights[f"b{i}"][:, 0],
                   f"norms.{i}.weight": weights[f"g{i}"], f"norms.{i}.bias": weights[f"be{i}"]}
    network.load_state_dict(loaded)
    return network.eval()


def rollout(network: SiMLPe, observed: np.ndarray, horizon: int) -> np.ndarray:
    """(windows, observed, nodes) mm -> (windows, horizon, nodes) mm, each step's forecast fed back."""
    frames = network.dct.shape[0]
    network.eval()
    with torch.no_grad():
        history = torch.from_numpy(observed.astype(np.float32)) / MM_PER_M
        forecast = []
        while sum(f.shape[1] for f in forecast) < horizon:
            step = torch.cat([network(chunk) for chunk in history[:, -frames:].split(1024)])
            forecast.append(step)
            history = torch.cat([history, step], dim=1)
    return (torch.cat(forecast, dim=1)[:, :horizon] * MM_PER_M).numpy()


def training_windows(observed: int) -> TrainingWindows:
    """Every window of observed + 10 frames of one 25 fps sampling of the training subjects, positions in mm."""
    spec = get_dataset("h36m")
    sequences = load_split(spec, "train", default_data_root())
    return TrainingWindows.build(sequences, scorer(spec, "positions"), observed + STEP, 1, torch.device("cpu"))


def train(windows: TrainingWindows, observed: int, steps: int, seed: int,
          checkpoint: Path | None = None) -> tuple[SiMLPe, float]:
    """The authors' recipe. With `checkpoint`, the run saves its whole state there every CHECKPOINT_EVERY steps
    and resumes from it when it exists, so a run of hours can span sessions and end where one unbroken run would."""
    torch.manual_seed(seed)
    augment = Augmenter(get_dataset("h36m").skeleton, Recipe(reverse_probability=0.5))
    network = SiMLPe(observed, windows.rows.shape[1])
    optimizer = torch.optim.Adam(network.parameters(), lr=3e-4, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(seed)
    run = {"observed": observed, "steps": steps, "seed": seed}
    first_step, earlier_seconds = 0, 0.0
    if checkpoint is not None and checkpoint.exists():
        state = torch.load(checkpoint, weights_only=False)
        if state["run"] != run:
            raise ValueError(f"{checkpoint} holds the run {state['run']}, not {run}")
        network.load_state_dict(state["network"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        first_step, earlier_seconds = state["step"], state["seconds"]
        print(f"resumed at step {first_step} of {steps}", flush=True)
    started = time.monotonic()

    def seconds() -> float:
        return earlier_seconds + time.monotonic() - started

    network.train()
    for step in range(first_step, steps):
        optimizer.param_groups[0]["lr"] = 3e-4 if step < steps * 3 // 4 else 1e-5
        batch = windows.batch(torch.randint(len(windows), (256,), generator=generator)) / MM_PER_M
        batch = augment(batch, generator)
        loss = motion_loss(network(batch[:, :observed]), batch[:, observed:], velocity_weight=1.0)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 2000 == 0 or step == steps - 1:
            print(f"step {step}: loss {loss.item() * MM_PER_M:.2f} mm, {seconds():.0f} s", flush=True)
        done = step + 1
        if checkpoint is not None and (done % CHECKPOINT_EVERY == 0 or done == steps):
            save_atomically({"run": run, "step": done, "seconds": seconds(), "network": network.state_dict(),
                             "optimizer": optimizer.state_dict(), "generator": generator.get_state()}, checkpoint)
    return network, seconds()


def score(network: SiMLPe, observed: int) -> dict:
    """S11 32-joint MPJPE (mm) per protocol and horizon, keyed as a results row stores them (ms as text)."""
    spec = get_dataset("h36m")
    results = evaluate(lambda poses: rollout(network, poses, 25), spec, load_split(spec, "val"), 25,
                       ("srnn8", "256"), observed_frames=observed)
    return {protocol: {str(ms): mm for ms, mm in results[protocol]["average"]["model"]["full"].items()}
            for protocol in ("srnn8", "256")}


def _cells(scores: dict) -> list[str]:
    """One row's scores, srnn8 then 256, as the table's cells."""
    return [" / ".join(f"{scores[p][str(ms)]:.2f}" for ms in HORIZONS_MS) for p in ("srnn8", "256")]


def table() -> str:
    lines = ["| observed frames | steps | seed | srnn8 " + " / ".join(map(str, HORIZONS_MS)) + " | 256 |",
             "|---|---|---|---|---|"]
    for row in read_rows(RESULTS):
        cells = _cells(row)
        lines.append(f"| {row['observed']} | {row['steps']} | {row['seed']} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def score_checkpoint(checkpoint: Path) -> tuple[dict, dict]:
    """A resumable run's weights as they stand, scored like a finished run's but not recorded: how a run of
    hours is going before it ends. Returns the saved state (its run and steps done) and the scores."""
    state = torch.load(checkpoint, weights_only=False)
    network = SiMLPe(state["run"]["observed"], state["network"]["spatial_in.weight"].shape[0])
    network.load_state_dict(state["network"])
    return state, score(network, state["run"]["observed"])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", nargs="?", choices=["run", "table", "score"], default="run",
                        help="score: the weights of --checkpoint as they stand, not recorded")
    parser.add_argument("--observed", type=int, default=10, help="observed frames (siMLPe's own: 50)")
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--out", type=Path, help="also save the weights here")
    parser.add_argument("--checkpoint", type=Path,
                        help="save the run's state here as it goes, and resume from it if it exists")
    args = parser.parse_args(argv)
    if args.command == "table":
        print(table())
        return
    torch.set_num_threads(args.threads)
    if args.command == "score":
        if args.checkpoint is None:
            parser.error("score needs --checkpoint")
        state, scores = score_checkpoint(args.checkpoint)
        cells = _cells(scores)
        print(f"{args.checkpoint}: step {state['step']} of {state['run']['steps']}, srnn8 {cells[0]}, 256 {cells[1]}")
        return
    network, seconds = train(training_windows(args.observed), args.observed, args.steps, args.seed,
                             args.checkpoint)
    if args.out:
        save_atomically(network.state_dict(), args.out)
    append_row(RESULTS, {"observed": args.observed, "steps": args.steps, "seed": args.seed,
                         "parameters": sum(p.numel() for p in network.parameters()), "seconds": round(seconds),
                         **score(network, args.observed)})
    print(table())


if __name__ == "__main__":
    main()
