"""The short-budget protocol for comparing training changes, and its table (docs/training.md).

    python bench/recipe.py run NAME [mgcn-train flags ...]   # train under the protocol, score, record
    python bench/recipe.py table                             # every recorded trial as markdown

Every trial trains `small`, T=10, on Human3.6M's training subjects with the same seed, one thread, and the
same wall-clock budget (two epochs, at most --minutes), so two trials can run side by side on this 2-core
machine under the same conditions. Its last checkpoint is then scored on S11 under srnn8 and 256 windows
(32-joint, mm) and appended to bench/results/recipe_trials.jsonl with the flags that made it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.records import append_row, read_rows  # noqa: E402
from model.data import get_dataset, load_split  # noqa: E402
from model.evaluate import load_predictor  # noqa: E402
from model.evaluation import evaluate  # noqa: E402
from model.train import main as mgcn_train  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "recipe_trials.jsonl"
PROTOCOL = ["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--seed", "0", "--threads", "1",
            "--epochs", "2"]


def score(run: Path) -> dict:
    """S11 srnn8 and 256 averages (32-joint, mm) of a run's last checkpoint, with its training log."""
    predict, _ = load_predictor(run / "last.pt")
    spec = get_dataset("h36m")
    results = evaluate(predict, spec, load_split(spec, "val"), 10, ("srnn8", "256"))
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    return {p: results[p]["average"]["model"]["full"] for p in ("srnn8", "256")} | {
        "epochs": [r["epoch"] for r in log], "val_by_epoch": [round(r["val_mpjpe_mm"], 2) for r in log],
        "seconds": log[-1]["seconds"]}


def run_trial(name: str, flags: list[str], minutes: float, runs: Path) -> dict:
    out = runs / name
    mgcn_train(PROTOCOL + ["--max-minutes", str(minutes), "--out", str(out)] + flags)
    row = {"name": name, "flags": " ".join(flags), "minutes": minutes, **score(out)}
    return append_row(RESULTS, row)


def table() -> str:
    rows = read_rows(RESULTS)
    lines = ["| trial | flags | srnn8 80 / 160 / 320 / 400 | mean | 256 80 / 160 / 320 / 400 | mean | val by epoch |",
             "|---|---|---|---|---|---|---|"]
    for row in rows:
        cells = []
        for protocol in ("srnn8", "256"):
            values = [row[protocol][ms] for ms in ("80", "160", "320", "400")]
            cells += [" / ".join(f"{v:.1f}" for v in values), f"{np.mean(values):.1f}"]
        lines.append(f"| {row['name']} | `{row['flags'] or '(paper recipe)'}` | " + " | ".join(cells)
                     + f" | {', '.join(map(str, row['val_by_epoch']))} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("run", help="train one trial under the protocol and record its scores")
    run.add_argument("name")
    run.add_argument("--minutes", type=float, default=11.0, help="wall-clock budget of the trial")
    run.add_argument("--runs", type=Path, default=Path("runs/protocol"))
    commands.add_parser("table", help="print every recorded trial")
    args, flags = parser.parse_known_args(argv)
    if args.command == "table":
        print(table())
        return
    print(json.dumps(run_trial(args.name, flags, args.minutes, args.runs)))


if __name__ == "__main__":
    main()
