"""The paper's Table V: the four variants trained with the same preset, budget and seed, as angle models
scored by MPJPE through forward kinematics (S11, 15-action average, 32-joint, mm), beside the paper's rows.

    python -m bench.paper.ablation run --minutes 60      # trains the four variants one after another, then prints
    python -m bench.paper.ablation run --epochs 4 --minutes 30 --parallel 2  # two at a time, one core each
    python -m bench.paper.ablation table                 # the table of what was recorded

Each variant: `small`, T=10, angles (`--representation expmap`), one thread, the same seed (`--seed`, 0 unless
given) and budget: a cosine schedule over `--epochs` (so a budget that ends the schedule compares annealed
networks), cut at `--minutes` of wall clock. Results go to bench/results/ablation.jsonl; the table ranks the
variants within each budget by their mean over the seeds recorded, since a seed alone moved one variant by
0.5-0.8 mm.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from itertools import groupby
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.records import RESULTS, append_row, command_line, read_rows
from model.data import get_dataset, load_split
from model.evaluate import load_predictor
from model.evaluation import evaluate
from model.train import main as mgcn_train

ROWS = RESULTS / "ablation.jsonl"
VARIANTS = {"w/o STM": ["stm=mean"], "w/o CS-B": ["cross_scale=false"],
            "w/o coarse-to-fine decoder": ["decoder=parallel"], "with all": []}
PAPER = {"w/o STM": (13.1, 26.8, 52.9, 63.5), "w/o CS-B": (12.6, 25.8, 51.9, 63.1),
         "w/o coarse-to-fine decoder": (12.9, 25.9, 52.1, 63.1), "with all": (12.5, 25.5, 50.8, 61.8)}
HORIZONS = ("80", "160", "320", "400")
PROTOCOL = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--representation", "expmap",
            "--threads", "1", "--schedule", "cosine", "--ema", "0.999", "--reverse", "0.5"]
DEFAULT_EPOCHS = 40  # the angle model's schedule; rows without an epochs field had it


def _budget(row: dict) -> tuple[float, int]:
    return row["minutes"], row.get("epochs", DEFAULT_EPOCHS)


def _seed(row: dict) -> int:
    return row.get("seed", 0)  # rows without a seed field had seed 0


def train_and_score(name: str, overrides: list[str], minutes: float, epochs: int, seed: int, runs: Path) -> dict:
    folder = f"{epochs}epochs-{minutes:g}min" + (f"-seed{seed}" if seed else "")  # budgets and seeds never mix
    out = runs / folder / name.replace(" ", "_").replace("/", "")
    flags = [f for o in overrides for f in ("--override", o)]
    mgcn_train(PROTOCOL + ["--seed", str(seed), "--epochs", str(epochs), "--max-minutes", str(minutes),
                           "--out", str(out)] + flags)
    predict, _ = load_predictor(out / "best.pt")
    spec = get_dataset("h36m")
    results = evaluate(predict, spec, load_split(spec, "val", representation="expmap"), 10, ("srnn8", "256"),
                       representation="expmap")
    row = {"variant": name, "overrides": overrides, "minutes": minutes, "epochs": epochs, "seed": seed,
           **{p: {k: results[p]["average"]["model"][k] for k in ("fk", "mae")} for p in ("srnn8", "256")}}
    return append_row(ROWS, row)


def table() -> str:
    rows = sorted(read_rows(ROWS), key=lambda row: (*_budget(row), _seed(row)))
    lines = ["| variant | budget | seed | ours srnn8 80 / 160 / 320 / 400 | ours 256 | paper (S5) |",
             "|---|---|---|---|---|---|"]
    for row in rows:
        ours = [" / ".join(f"{row[p]['fk'][ms]:.1f}" for ms in HORIZONS) for p in ("srnn8", "256")]
        paper = " / ".join(f"{v:.1f}" for v in PAPER[row["variant"]])
        minutes, epochs = _budget(row)
        label = f"{epochs} epochs, at most {minutes:g} min"
        lines.append(f"| {row['variant']} | {label} | {_seed(row)} | {ours[0]} | {ours[1]} | {paper} |")
    paper_order = sorted(PAPER, key=lambda v: np.mean(PAPER[v]))
    for (minutes, epochs), budget in groupby(rows, key=_budget):
        budget = list(budget)
        mean_256 = {variant: np.mean([r["256"]["fk"][ms] for r in budget if r["variant"] == variant
                                      for ms in HORIZONS]) for variant in {r["variant"] for r in budget}}
        seeds = sorted({_seed(r) for r in budget})
        lines.append(f"\nranking at {epochs} epochs, at most {minutes:g} min, seeds {seeds}, best first: ours (256, "
                     f"mean over seeds and horizons) {sorted(mean_256, key=mean_256.get)}; paper {paper_order}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = command_line("bench.paper.ablation", __doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="train and score the four variants")
    run.add_argument("--minutes", type=float, default=60.0, help="wall-clock budget of each variant")
    run.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS, help="each variant's cosine schedule")
    run.add_argument("--seed", type=int, default=0, help="every variant's seed")
    run.add_argument("--runs", type=Path, default=Path("runs/ablation"))
    run.add_argument("--parallel", type=int, default=1, choices=range(1, 5), metavar="N",
                     help="variants trained at once, one thread each (at most the cores)")
    commands.add_parser("table", help="print the table of what was recorded")
    args = parser.parse_args(argv)
    if args.command == "run":
        # spawned, not forked: each variant starts torch afresh in its own process
        with ProcessPoolExecutor(args.parallel, mp_context=multiprocessing.get_context("spawn")) as pool:
            runs = [pool.submit(train_and_score, name, overrides, args.minutes, args.epochs, args.seed, args.runs)
                    for name, overrides in VARIANTS.items()]
            for run_done in tqdm(runs, desc="variants", unit="variant"):
                run_done.result()  # a failed variant fails the command
    print(table())


if __name__ == "__main__":
    main()
